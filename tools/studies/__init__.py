"""Studies that reproduce and extend the paper: rate-distortion, Table 1, loss sweeps, the demo."""
