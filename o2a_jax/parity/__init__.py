"""Comparison with the official PyTorch code: an eager-torch port of the model (`torch_model`),
the official training step on it (`torch_train`), the official batch layout (`batch_file`) and
the train-step comparison (`train_step`, `python -m o2a_jax.compare --train-step`). Needs torch
(the dev / torch extra) except `batch_file` and the reference-folder mode of `train_step`."""
