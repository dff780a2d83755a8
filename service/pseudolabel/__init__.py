"""The `kind: pseudolabel` job: its kind (`kind.PseudoLabelKind`: decode + flow -> prior on a replica -> masks ->
side-car label tar, registered in `service.runtime.kinds`), the replica's work (`worker.PriorWorker`),
`job.run_pseudolabel_job` and the `egomono4d pseudolabel` command (`cmd_pseudolabel`). The labels themselves
are the library's (`egomono4d.pseudolabel`)."""
