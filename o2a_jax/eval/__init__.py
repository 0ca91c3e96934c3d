"""Evaluation of One2Any: the paper's protocols, the jitted hot path, metrics and reports.

Modules:
  protocols       per-protocol settings (LINEMOD, LM-O, YCB-V, YCB-V tracking, Real275, TYO-L,
                  synthetic held-out objects); official test preprocessing as defaults
  paper_numbers   the paper's One2Any results, quoted in the reports
  predictors      ROC predictors: the model (also in tracking form) or an injected oracle
  solver          the batched pose solver over geometry.ransac (corrected or official)
  runner          batched, jitted predict + solve over a pair source; invalid / skipped counts
  progress        the progress bar (pairs/s, ETA)
  scoring         per-pair errors (o2a_jax.metrics + VSD) and the summary tables
  vsd             Visible Surface Discrepancy with the project renderer
  reports         results.json, report.md, BOP CSV, curves, histograms, pose overlays
  drawing         OpenCV pictures: pose overlays, ROC maps, charts
  sources         dataset readers as evaluation sources; synthetic_source: held-out objects
  loading         checkpoints (train.py work directories, converted weights) and configs
  pipeline        `evaluate(EvalRequest)`: everything above, behind eval.py
"""
