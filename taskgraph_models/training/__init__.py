"""Training, evaluation, cross-validation, finetuning and checkpoints."""
