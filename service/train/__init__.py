"""The `kind: train` job on Ray Train: the driver (`driver`), the per-worker loop (`loop`), the cluster it
asks for (`cluster`), its dashboard metrics (`metrics`) and the `egomono4d train` command (`cmd_train`)."""
