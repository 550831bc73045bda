"""The paper's experiments and sweeps, run on the distributed stack."""
