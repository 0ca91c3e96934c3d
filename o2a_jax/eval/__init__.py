"""Evaluation of One2Any: the paper's protocols, batched runs, metrics and reports.

The rules it implements are in docs/evaluation.md (cited as "evaluation.md §N").

Prediction (model, predictors, solver, pose step, batching) is `o2a_jax.inference.session`'s.
Modules:
  protocols       per-protocol settings (LINEMOD, LM-O, YCB-V, YCB-V tracking, T-LESS, Real275,
                  TYO-L, synthetic held-out objects); official test preprocessing as defaults
  paper_numbers   the paper's One2Any results, quoted in the reports
  runner          an inference session over a pair source; invalid / skipped pairs, timing
  failures        targets without a scored pose: reasons, failure rows
  progress        the progress bar (pairs/s, ETA)
  scoring         per-pair errors (o2a_jax.metrics + VSD) and the summary tables
  vsd             Visible Surface Discrepancy with the project renderer
  reports         results.json, report.md, BOP CSV, curves, histograms, pose overlays
  view_eval_source  `ViewEvalSource`: ids + records + query view over a data ViewSource
  sources         dataset readers as evaluation sources; synthetic_source: held-out objects
  pipeline        `evaluate(EvalRequest)`: everything above, behind eval.py
"""
