"""Training on Ray: the `kind: pseudolabel` job (on the service runtime, `service.runtime.kinds`) and the
`kind: train` job (Ray Train)."""
