"""The `kind: reconstruct` job: its kind (`kind.ReconstructKind`, registered in `service.runtime.kinds`), its
stages (`stages`: decode, correspond, infer, finish), the records between them (`records`), the predictors a
replica hosts (`predictors`, `fit_predictor`) and the replica's work (`worker.ReconstructWorker`).

The geometry and model code is the library's (`egomono4d.reconstruction`, `egomono4d.model`, ...); the stages
only adapt it to the runtime."""
