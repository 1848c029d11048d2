"""Layer 4c, the neural model: DiffusionNet, the NFR network, code fitting, checkpoints, data sets, evaluation and training."""
