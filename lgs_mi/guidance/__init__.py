"""Diffusion guidance for inpainting what no camera saw: score distillation (SDS) against a diffusion prior.

- ``config``: typed settings (prior, SDS maths, SDS cameras, schedule) with the recipe's defaults.
- ``sds``: the :class:`Prior` interface every prior implements and :class:`SDS`, the loss whose image gradient is
  w(t)(ε̂ − ε) carried back through the prior's encoder.
- ``cameras``: the SDS view sampler (distance, elevation, stratified azimuth, fovy, zoom-ins, prompt direction).
- ``sd``: Stable Diffusion 1.5 + ControlNet-OpenPose (+ TAESD) from local folders (nothing downloads).
- ``embedded``, ``prior_data``, ``prior_train``: the compact pixel-space prior that ships with the package, the
  Mitsuba renders it is trained on, and its training.
- ``hook``: the stage trainer's SDS term (Dr.Jit renders → ``dr.wrap`` → torch prior → gradients into surfels).

Importing this package loads neither torch nor diffusers; the modules that need them import them when used.
"""
