"""The evaluation protocol that `fit`, `real` and `evaluate` share (one implementation of each concept):

- `splits`: honest splits of regression rows (by episode, leave-one-episode-out folds, contiguous blocks
  separated by the model's memory, the estimation/validation protocol of one recording, held-out episodes)
  and the frame-random split as a labelled comparison;
- `scoring`: one-step and free-run predictions, fit %, RMSE, Euclidean error, the divergence rule;
- `baselines`: the trivial predictor, the least-squares ARX/FIR on the network's regressors (the one ARX),
  the anchors (SysIdentPy, N4SID);
- `protocol`: one model on one split (train, score, baselines beside it);
- `folds`: leave-one-episode-out folds and paired variants;
- `intervals`: Student-t intervals over folds, paired differences, a bootstrap over whole groups;
- `verdicts`: where a network loses, and which candidate is best;
- `experiment`: the fit protocol for one model specification.

Layering: this package reads `nn/`, `lerobot_io/`, `params`, `errors` and `parallel`; never `stages/` or the
CLI."""
