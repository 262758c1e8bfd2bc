# The built-in demo scene of `lgs-mi demo` (fields of lgs_mi.demo.DemoConfig; CLI: --quick shrinks it).
subject: humanoid          # procedural two-layer surfel subject (lgs_mi.shapes.humanoid)
surfels: 30000             # body + garment surfels
garment_fraction: 0.3
views: 4                   # cameras on a ring around the subject, for the showcase renders
resolution: 256
camera_distance: 2.2       # metres from the subject's vertical axis
fov_y_deg: 50
K: 32
validation_seeds: 3        # seeds per scene family of the renderer cross-check
fit_surfels: 6000          # renderer smoke fit: perturbed copy fitted back to target views
fit_views: 4
fit_resolution: 128
fit_iterations: 60
dataset_scene: male_tshirt_trousers   # scenes/<name>.yaml rendered as a dataset by the demo (empty to skip)
dataset_resolution: 128
decompose_preset: quick     # the decomposition of that dataset: stage 1, mesh, stages 2 to 4 ("" skips it)
decompose_set: [stage2.iterations=300, stage3.iterations=300]   # quick's 400-iteration schedule, cut at 300
mesh_resolution: 192
repose: [arms_raised, seated_bend]   # step 7: the layers reposed (lgs-mi repose); [] skips it
