"""Inference with One2Any: load a model, predict ROC maps, solve poses (no dataset, no metric).

Modules:
  loading     checkpoints (train.py work directories, converted weights) and configs
  layout      the out-major kernel layout the CPU-tuned convolutions run with
  predictors  ROC predictors: the model (also in tracking form) or an injected oracle
  solver      the batched pose solver over geometry.ransac (corrected or official)
  pose_step   the jitted per-batch step: ROC -> points -> solver -> absolute pose
  session     `InferenceSession`: model + layout + predictor + solver + step, batched (padding,
              the RNG per batch, the once-encoded tracking reference); the API and eval use it
  estimator   `PoseEstimator`: the Python API on RGB-D frames
  predict     `python -m o2a_jax.inference.predict`: the API on image files
  drawing     OpenCV pictures: pose overlays, ROC maps, charts
Evaluation (`o2a_jax.eval`) imports this package; nothing here imports evaluation or training.
"""
