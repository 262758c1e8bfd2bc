"""Stage training: one trainer skeleton (``trainer.Trainer``) for all stages, a Dr.Jit Adam whose state can be
checkpointed and resized by densification (``optim``), the 2DGS densification strategy (``strategy``), typed
configs with presets (``config``) and the dataset loader (``data``)."""
