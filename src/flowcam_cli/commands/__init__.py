"""The commands, one module each, each the sequence of stages it runs: `poses`, `finetune`,
`render`, `batch`. They never print or exit: progress and warnings go to a `progress.Reporter`,
failures raise `errors.FlowcamError`s, results are returned (and written)."""
