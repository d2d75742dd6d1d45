"""Laplace-approximate Bayesian model evidence of policy classes (imported as ``wtfg.evidence``)."""
