"""Proprioceptive state estimator: contact-aided invariant EKF with soft stance feet."""
