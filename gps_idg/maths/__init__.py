"""Pure numerics: costs, LQR and the dynamic game, C-steps, iLQG / iDG, linear-Gaussian
controllers and dynamics fits. Numpy (numba, scikit-learn, scipy inside), no loop, stage, env or
torch (docs/architecture.md)."""
