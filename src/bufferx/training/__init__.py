"""Training of Mini-SpinNet and CostNet on simulated scans (docs/ALGORITHM.md section 9).

Sits on top of the algorithm: it reuses the pipeline's own stage functions to cut
patches, so the networks see exactly what inference feeds them. Never imported by
the algorithm.
"""
