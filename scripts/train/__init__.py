"""Training of the StereoFlow reference: the trainer (train.py), the StereoDiT bench (dit_lab.py),
diagnostics, the f16 export and the synthetic scene generator (synth/)."""
