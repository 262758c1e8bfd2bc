"""Mutation testing of the cross-checks: planted bugs that the checks must catch.

Each :class:`Mutant` is a one-line source edit of ``lgs_mi`` (the old text must occur exactly once in its file, so
a mutant can never go stale silently). ``run_mutants`` copies the package into a temporary folder per mutant,
applies the edit there (the working tree is never touched) and runs the check in a child process whose
``PYTHONPATH`` puts the copy first; the child verifies that it imported the copy. Checks:

- ``renderer`` mutants run the renderer cross-check (``crosscheck.run_scene``, seed 0, every family in turn) and
  are *caught* when some numeric check exceeds ``MARGIN`` × its tolerance (error / tolerance ≥ 3); a failing
  family property alone is reported but does not count as caught;
- ``mitsuba`` mutants (camera conventions) run ``lgs-mi validate mitsuba`` and are caught when it fails;
- mutants of the other differentiable pieces (image losses, normal consistency, segmentation, posing, camera
  corrections, SDS) run the pytest tests that hold those pieces against a torch version or finite differences,
  and are caught when a test fails.

A control run (no edit) must pass, or the harness itself is broken. ``lgs-mi validate renderer --mutants`` prints
the table (mutant, kind, caught by which check, margin) and fails if any mutant survives.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

MARGIN = 3.0
PKG = Path(__file__).resolve().parents[1] / "lgs_mi"


@dataclass(frozen=True)
class Mutant:
    name: str
    kind: str          # shared (a value both sides once shared), forward, gradient (forward unchanged), stats,
    #                    training (margin-proxy path), camera, piece (a differentiable piece outside the renderer)
    file: str          # relative to lgs_mi/
    old: str
    new: str
    tests: tuple = ()  # pytest node ids (relative to the repository) for kind "piece"; empty: the cross-check
    check: str = "renderer"   # or "mitsuba": ``lgs-mi validate mitsuba`` must fail


M = Mutant
SCORED_RAYS = "tests/test_render.py::test_scored_renders_average_n_by_n_rays_per_pixel_with_the_pixels_low_pass"
RENDERER = (
    # shared-mode: a default or convention the reference used to receive from lgs_mi
    M("default_T_min", "shared", "render/options.py", "    T_min: float = 1e-4", "    T_min: float = 1e-3"),
    M("default_alpha_max", "shared", "render/options.py", "    alpha_max: float = 0.99", "    alpha_max: float = 0.995"),
    M("default_alpha_min", "shared", "render/options.py", "    alpha_min: float = 1.0 / 255.0",
      "    alpha_min: float = 1.0 / 128.0"),
    M("default_near", "shared", "render/options.py", "    near: float = 0.2", "    near: float = 0.25"),
    M("default_lowpass_sigma", "shared", "render/options.py", "    lowpass_sigma_px: float = 1.0 / math.sqrt(2.0)",
      "    lowpass_sigma_px: float = 1.0"),
    M("default_support", "shared", "render/options.py",
      "    support_sigmas: float = math.sqrt(2.0 * math.log(255.0))", "    support_sigmas: float = 3.0"),
    M("support_opacity_halved", "forward", "render/surfel_math.py",
      "dr.sqrt(dr.maximum(2.0 * dr.log(opacity / opts.alpha_min), 0.0))",
      "dr.sqrt(dr.maximum(dr.log(opacity / opts.alpha_min), 0.0))"),
    M("default_dist_near", "shared", "render/options.py", "    dist_near: float = 0.2", "    dist_near: float = 0.1"),
    M("look_at_focal_from_width", "shared", "render/camera.py",
      "fx = 0.5 * height / np.tan(np.radians(fov_y_deg) / 2)", "fx = 0.5 * width / np.tan(np.radians(fov_y_deg) / 2)"),
    M("pixel_centre_at_corner", "shared", "render/camera.py", "px = mi.Float(idx % w) + 0.5", "px = mi.Float(idx % w)"),
    M("lowpass_floor_focal_fy", "shared", "render/__init__.py",
      "return opts.lowpass_floor(dist, 0.5 * (camera.fx + camera.fy))", "return opts.lowpass_floor(dist, camera.fy)"),
    M("lowpass_floor_mean_centre", "shared", "render/__init__.py", "centre = 0.5 * (m.min(0) + m.max(0))",
      "centre = m.mean(0)"),
    # cameras
    M("ray_x_uses_fy", "camera", "render/camera.py", "(px - op(self.cx)) / op(self.fx)",
      "(px - op(self.cx)) / op(self.fy)"),
    M("ray_principal_point_swapped", "camera", "render/camera.py", "(py - op(self.cy)) / op(self.fy)",
      "(py - op(self.cx)) / op(self.fy)"),
    M("ray_rotation_transposed", "camera", "render/camera.py",
      "r = [[op(self.c2w[i, j]) for j in range(3)] for i in range(3)]",
      "r = [[op(self.c2w[j, i]) for j in range(3)] for i in range(3)]"),
    M("projected_centre_x_uses_fy", "camera", "render/surfel_math.py",
      "c2d = mi.Point2f(fx * cx_cam / safe_z + cx, fy * cy_cam / safe_z + cy)",
      "c2d = mi.Point2f(fy * cx_cam / safe_z + cx, fy * cy_cam / safe_z + cy)"),
    # forward maths
    M("quaternion_order_xyzw", "forward", "render/surfel_math.py", "w, x, y, z = q.x, q.y, q.z, q.w",
      "x, y, z, w = q.x, q.y, q.z, q.w"),
    M("normal_faces_away", "forward", "render/surfel_math.py", "n_facing = dr.select(denom < 0, n, -n)",
      "n_facing = dr.select(denom > 0, n, -n)"),
    M("sh_degree1_sign", "forward", "render/surfel_math.py", "res += -SH_C1 * y * c(1) + SH_C1 * z * c(2)",
      "res += SH_C1 * y * c(1) + SH_C1 * z * c(2)"),
    M("sh_degree2_constant", "forward", "render/surfel_math.py", "SH_C2 = (1.0925484305920792, -1.0925484305920792,",
      "SH_C2 = (1.0925484305920792, 1.0925484305920792,"),
    M("sh_degree3_term", "forward", "render/surfel_math.py", "SH_C3[1] * xy * z * c(10)", "SH_C3[1] * xy * c(10)"),
    M("lowpass_filter_inv_square_1", "forward", "render/surfel_math.py",
      "rho2d = opts.lowpass_inv_square * dr.squared_norm(pix - c2d)",
      "rho2d = 0.5 * opts.lowpass_inv_square * dr.squared_norm(pix - c2d)"),
    M("alpha_unclamped", "forward", "render/surfel_math.py",
      "alpha = dr.minimum(opts.alpha_max, op * dr.exp(-0.5 * rho))", "alpha = op * dr.exp(-0.5 * rho)"),
    M("depth_is_ray_distance", "forward", "render/surfel_math.py",
      "z = t * (d.x * fwd[0] + d.y * fwd[1] + d.z * fwd[2])", "z = t"),
    # (the near test in eval_hits, z >= near, is backed by the tracer starting each ray at the near plane: editing
    #  either one alone changes nothing, an equivalent mutant; the start is what can go wrong unnoticed)
    M("rays_start_past_near_plane", "forward", "render/tracer.py",
      "t_near = opts.near / dr.maximum(", "t_near = 2 * opts.near / dr.maximum("),
    M("termination_threshold_10x", "forward", "render/composite.py",
      "include = dr.detach(T_before * (1.0 - alpha)) >= opts.T_min",
      "include = dr.detach(T_before * (1.0 - alpha)) >= 10 * opts.T_min"),
    M("kbuffer_one_slot_short", "forward", "render/tracer.py", "go_on = hit & (T >= opts.T_min) & (count < K)",
      "go_on = hit & (T >= opts.T_min) & (count < K - 1)"),
    M("median_uses_T_after", "forward", "render/composite.py",
      "cand = (dr.detach(w) > 0) & (dr.detach(T_before) > 0.5)",
      "cand = (dr.detach(w) > 0) & (dr.detach(T_before * (1.0 - alpha)) > 0.5)"),
    M("distortion_on_metric_depth", "forward", "render/composite.py",
      "m = (zf / (zf - zn)) * (1.0 - zn / dr.select(z > 1e-6, z, 1e-6))", "m = z"),
    M("labels_reversed", "forward", "render/composite.py",
      "labels = [bsum(dr.select(layer == l, w, 0.0)) for l in range(num_labels)]",
      "labels = [bsum(dr.select(layer == num_labels - 1 - l, w, 0.0)) for l in range(num_labels)]"),
    # gradient-only: the forward pass is unchanged
    M("detach_distortion_depth", "gradient", "render/composite.py",
      "m = (zf / (zf - zn)) * (1.0 - zn / dr.select(z > 1e-6, z, 1e-6))",
      "m = (zf / (zf - zn)) * (1.0 - zn / dr.select(z > 1e-6, dr.detach(z), 1e-6))"),
    M("detach_transmittance", "gradient", "render/composite.py", "w = dr.select(include, T_before * alpha, 0.0)",
      "w = dr.select(include, dr.detach(T_before) * alpha, 0.0)"),
    M("detach_view_direction", "gradient", "render/surfel_math.py", "dirs = dr.normalize(rel)",
      "dirs = dr.normalize(dr.detach(rel))"),
    M("detach_lowpass_centre", "gradient", "render/surfel_math.py",
      "rho2d = opts.lowpass_inv_square * dr.squared_norm(pix - c2d)",
      "rho2d = opts.lowpass_inv_square * dr.squared_norm(pix - dr.detach(c2d))"),
    M("fixed_point_sum_scaled_back_by_half", "gradient", "render/gather.py",
      "unscale = _pow2(-e)", "unscale = _pow2(1 - e)"),
    # densification statistics
    M("probe_x_uses_fy", "stats", "render/surfel_math.py", "p + right * (probe.x * czd / fx)",
      "p + right * (probe.x * czd / fy)"),
    M("max_weight_summed", "stats", "render/composite.py", "dr.scatter_reduce(dr.ReduceOp.Max, max_w,",
      "dr.scatter_reduce(dr.ReduceOp.Add, max_w,"),
    # the training render path
    M("octagon_proxy_inside_its_support", "forward", "render/proxies.py",
      "_TAN8 = 0.41421356237309503    # tan(π/8)", "_TAN8 = 0.2"),
    M("margin_proxies_not_resorted", "training", "render/__init__.py", "if proxy.margin > 0 and not built:",
      "if False:"),
)
PIECES = (
    M("ssim_c2", "piece", "losses/image.py", "C1, C2 = 0.01 ** 2, 0.03 ** 2", "C1, C2 = 0.01 ** 2, 0.3 ** 2",
      ("tests/test_losses.py::test_ssim_matches_torch_and_gradients_match",)),
    M("depth_normals_rotation_transposed", "piece", "losses/geometry.py",
      "op(R[i, 0]) * n.x + op(R[i, 1]) * n.y + op(R[i, 2]) * n.z",
      "op(R[0, i]) * n.x + op(R[1, i]) * n.y + op(R[2, i]) * n.z",
      ("tests/test_losses.py::test_normals_from_depth_of_a_plane",)),
    M("l1_squared", "piece", "losses/image.py", "return _masked_mean(dr.abs(pred.array - target.array), mask, H, W, C)",
      "return _masked_mean(dr.square(pred.array - target.array), mask, H, W, C)",
      ("tests/test_losses.py::test_l1_masked_and_shape_errors",)),
    M("normal_consistency_unweighted", "piece", "losses/geometry.py",
      "dot = sum(g(normal.array, c) * g(nd, c) for c in range(3)) * a", "dot = sum(g(normal.array, c) * g(nd, c) for c in range(3))",
      ("tests/test_losses.py::test_normal_consistency_value_matches_a_numpy_reference",)),
    M("hidden_coverage_outer_channel", "piece", "losses/segmentation.py", "    l0 = dr.gather(mi.Float, labels.array, j * L)\n    m = mask.array",
      "    l0 = dr.gather(mi.Float, labels.array, j * L + 1)\n    m = mask.array",
      ("tests/test_decompose.py::test_hidden_coverage_matches_a_torch_reference_value_and_gradient",)),
    M("segmentation_garment_target", "piece", "losses/segmentation.py", "mg * (dr.abs(l0) + dr.abs(l1 - a))",
      "mg * (dr.abs(l0) + dr.abs(l1))",
      ("tests/test_decompose.py::test_segmentation_matches_a_torch_reference_value_and_gradient",)),
    M("segmentation_background_ignores_coverage", "piece", "losses/segmentation.py", "mo * dr.abs(l0 + l1 - a)",
      "mo * dr.abs(l0 + l1)",
      ("tests/test_decompose.py::test_segmentation_with_coverage_targets_matches_a_torch_reference",)),
    M("segmentation_coverage_not_wired", "piece", "train/stages/layered.py", "M.background, M.coverage)",
      "M.background, None)",
      ("tests/test_decompose.py::test_segmentation_targets_are_the_views_coverage",)),
    M("carried_light_not_turned_to_the_camera", "piece", "dataset/mitsuba_gt.py",
      "n_there = dr.select(front, n_there, -n_there)", "n_there = n_there",
      ("tests/test_dataset.py::test_carried_lighting_is_the_light_where_the_point_was",)),
    M("carried_light_barycentrics_swapped", "piece", "dataset/mitsuba_gt.py", "u * c[1] + v * c[2]",
      "v * c[1] + u * c[2]", ("tests/test_dataset.py::test_carried_lighting_takes_the_shadows_of_the_pose_it_was_lit_in",)),
    M("carried_light_shadows_traced_now", "piece", "dataset/mitsuba_gt.py", "irradiance(lit_as.scene, n_there",
      "irradiance(self.scene, n_there",
      ("tests/test_dataset.py::test_carried_lighting_takes_the_shadows_of_the_pose_it_was_lit_in",)),
    M("skin_shading_untrimmed", "piece", "train/stages/skin_shading.py",
      "w = np.where(r <= TRIM * 1.4826 * max(np.median(r), 1e-12), 1.0, 1e-3)", "w = np.ones(len(X))",
      ("tests/test_decompose.py::test_skin_shading_is_the_seen_skins_colour_at_the_normal",)),
    M("skin_shading_not_wired", "piece", "train/stages/inner.py",
      'return self._body_normal if self.cfg.skin_shading == "normal" else None', "return None",
      ("tests/test_decompose.py::test_after_the_last_step_unseen_inner_surfels_take_the_prior_colour",)),
    M("stage4_holds_nothing", "piece", "train/stages/joint.py", "for k in HOLD_UNSEEN[self.cfg.hold_unseen]}", "for k in ()}",
      ("tests/test_decompose.py::test_stage4_refines_both_layers_holds_the_unseen_inner_surfels_and_resumes_bit_exact",)),
    M("stage4_clips_the_inner_layer_as_the_outer", "piece", "train/stages/joint.py",
      "for n, c in zip(rows, self.clips)", "for n, c in zip(rows, self.clips[::-1])",
      ("tests/test_decompose.py::test_stage4_refines_both_layers_holds_the_unseen_inner_surfels_and_resumes_bit_exact",)),
    M("posed_tangent_not_orthogonalised", "piece", "body/canonical.py",
      "tv2 = dr.normalize(b - dr.dot(b, tu2) * tu2)", "tv2 = dr.normalize(b)",
      ("tests/test_canonical.py::test_posing_matches_numpy_reference_and_keeps_rotations",)),
    M("camera_correction_axes_swapped", "piece", "train/camera_refine.py",
      "q = mi.Vector4f(1.0, 0.5 * w.x, 0.5 * w.y, 0.5 * w.z)", "q = mi.Vector4f(1.0, 0.5 * w.x, 0.5 * w.z, 0.5 * w.y)",
      ("tests/test_train.py::test_camera_correction_is_a_camera_motion_with_exact_gradients",)),
    M("binding_stretch_gradient_detached", "piece", "mesh/binding.py", "ls.x + dr.log(dr.norm(du))",
      "ls.x + dr.log(dr.norm(dr.detach(du)))", ("tests/test_animate.py::test_binding_gradients_match_finite_differences",)),
    M("binding_rotation_transposed", "piece", "mesh/binding.py",
      "Q = lambda v: v + dF[0] * dr.dot(F0[0], v) + dF[1] * dr.dot(F0[1], v) + dF[2] * dr.dot(F0[2], v)",
      "Q = lambda v: v + F0[0] * dr.dot(dF[0], v) + F0[1] * dr.dot(dF[1], v) + F0[2] * dr.dot(dF[2], v)",
      ("tests/test_animate.py::test_a_rigid_motion_of_the_mesh_is_the_same_motion_of_the_cloud",)),
    M("binding_normal_offset_not_moved", "piece", "mesh/binding.py", "dB = lambda k: k.x * d1 + k.y * d2 + k.z * dn",
      "dB = lambda k: k.x * d1 + k.y * d2", ("tests/test_animate.py::test_a_rigid_motion_of_the_mesh_is_the_same_motion_of_the_cloud",
                                              "tests/test_animate.py::test_binding_gradients_match_finite_differences")),
    M("garment_clearance_over_the_inner_mesh_only", "piece", "mesh/deform.py",
      "return np.minimum(body_depth(garment_v, *inner_mesh)[0], body_depth(garment_v, *body_mesh)[0])",
      "return body_depth(garment_v, *inner_mesh)[0]",
      ("tests/test_animate.py::test_a_garment_keeps_its_clearance_over_the_body_where_its_inner_layer_has_a_hole",)),
    M("keep_behind_past_the_boundary_too", "piece", "mesh/garment.py",
      "near &= np.linalg.norm(v - s[:, None] * n, axis=1) < foot", "near &= True",
      ("tests/test_decompose.py::test_keep_behind_moves_points_in_front_of_the_outer_layer_behind_its_local_depth_only",)),
    M("keep_behind_beyond_its_reach", "piece", "mesh/garment.py",
      "d, i = query(self.tree, x, distance_upper_bound=reach)\n        near = d < reach",
      "d, i = query(self.tree, x)\n        near = d < np.inf",
      ("tests/test_animate.py::test_points_under_a_garment_sheet_go_behind_its_surfels_and_no_others_move",)),
    M("keep_behind_deepest_as_the_median", "piece", "mesh/garment.py",
      '(np.nanmedian if depth == "median" else np.nanmin)(offs[enough], axis=1)', "np.nanmedian(offs[enough], axis=1)",
      ("tests/test_decompose.py::test_keep_behind_moves_points_in_front_of_the_outer_layer_behind_its_local_depth_only",)),
    M("keep_behind_facing_ignored", "piece", "mesh/garment.py",
      'near &= np.einsum("ij,ij->i", np.asarray(facing, np.float64), n) > 0.0', "near &= True",
      ("tests/test_animate.py::test_points_under_a_garment_sheet_go_behind_its_surfels_and_no_others_move",)),
    M("escape_without_the_least_gap", "piece", "mesh/deform.py", "        if not escaped.all():   # the exit plus",
      "        if False:   # the exit plus",
      ("tests/test_animate.py::test_an_escape_whose_clearance_lands_in_another_part_takes_the_least_gap",)),
    M("fixed_point_peak_of_the_first_component", "piece", "render/gather.py",
      "top = b if top is None else dr.maximum(top, b)", "top = b if top is None else top",
      ("tests/test_render.py::test_fixed_point_sum_is_order_free_and_exact_to_float32",)),
    M("fixed_point_nan_of_the_last_component_only", "piece", "render/gather.py",
      "all_finite = f if all_finite is None else all_finite & f", "all_finite = f",
      ("tests/test_render.py::test_fixed_point_sum_is_order_free_and_exact_to_float32",)),
    M("backward_float_atomics", "piece", "render/options.py", "    deterministic: bool = True",
      "    deterministic: bool = False", ("tests/test_render.py::test_backward_pass_is_the_same_bits_at_several_threads",)),
    M("depth_normals_float_atomics", "piece", "losses/geometry.py",
      "zz, = exact_gather((z,), mi.UInt32(dr.select(ok, yy * W + xx, 0)), ok)",
      "zz = dr.gather(mi.Float, z, mi.UInt32(dr.select(ok, yy * W + xx, 0)), ok)",
      ("tests/test_losses.py::test_depth_normals_backward_is_the_same_bits_at_several_threads",)),
    M("unseen_colours_not_detached", "piece", "train/stages/base.py",
      "return x * keep + dr.detach(x) * (1.0 - keep)", "return x * keep + x * (1.0 - keep)",
      ("tests/test_decompose.py::test_detach_rows_stops_the_gradient_of_the_unkept_rows_only",)),
    M("skin_colours_nearest_not_median", "piece", "train/stages/base.py",
      "out = np.median(seen_sh[idx], axis=1)", "out = seen_sh[idx][:, 0]",
      ("tests/test_decompose.py::test_skin_colours_continue_a_seen_garment_a_little_then_are_the_skin_tone",)),
    M("unseen_recolour_never_runs", "piece", "train/stages/inner.py",
      "if it == self.cfg.iterations - 1 and self.recolours_at_end():",
      "if it == self.cfg.iterations and self.recolours_at_end():",
      ("tests/test_decompose.py::test_after_the_last_step_unseen_inner_surfels_take_the_prior_colour",)),
    M("support_box_not_octagon", "piece", "render/surfel_math.py",
      "ext.x, ext.y, 1 + support_tol)", "ext.x, ext.y, 1 + support_tol, octagon=False)",
      ("tests/test_render.py::test_octagon_and_square_proxies_find_the_same_hits",)),
    M("margin_octagon_checked_as_its_box", "piece", "render/proxies.py",
      'octagon=entry.shape == "octagon")', "octagon=False)",
      ("tests/test_render.py::test_a_move_out_through_a_stale_octagons_slanted_edge_rebuilds_the_proxies",)),
    M("fast_proxies_instanced_off_their_surfels", "piece", "render/proxies.py",
      '"instance": mi.load_dict({"type": "instance", "group": group})',
      '"instance": mi.load_dict({"type": "instance", "group": group, "to_world": mi.ScalarTransform4f().scale(0.999)})',
      ("tests/test_render.py::test_margin_proxies_are_built_fast_and_find_the_hits_of_the_high_quality_build",)),
    M("fast_proxies_shape_threshold_ignored", "piece", "render/options.py",
      "per_surfel = OCTAGON_RAYS_PER_SURFEL_FAST if fast else OCTAGON_RAYS_PER_SURFEL",
      "per_surfel = OCTAGON_RAYS_PER_SURFEL",
      ("tests/test_render.py::test_octagon_and_square_proxies_find_the_same_hits",)),
    M("pixel_mask_ignored", "piece", "render/tracer.py",
      "dr.full(mi.Bool, True, R) if traced is None else mi.Bool(traced)", "dr.full(mi.Bool, True, R)",
      ("tests/test_render.py::test_a_pixel_mask_traces_those_pixels_to_the_same_bits_and_misses_the_rest",)),
    M("skin_tone_of_the_nearest_skin", "piece", "train/stages/base.py",
      "out[far] = np.median(skin_sh, axis=0)", "out[far] = seen_sh[idx[far, 0]]",
      ("tests/test_decompose.py::test_skin_colours_continue_a_seen_garment_a_little_then_are_the_skin_tone",)),
    M("push_under_outwards", "piece", "mesh/garment.py", "out[todo] -= (s + depth)[:, None] * n",
      "out[todo] += (s + depth)[:, None] * n",
      ("tests/test_decompose.py::test_push_under_moves_points_over_the_surface_to_the_depth_under_it_only",)),
    M("keep_behind_outwards", "piece", "mesh/garment.py", "out[idx] -= (s[idx] - ref[sel])[:, None] * n[idx]",
      "out[idx] += (s[idx] - ref[sel])[:, None] * n[idx]",
      ("tests/test_decompose.py::test_keep_behind_moves_points_in_front_of_the_outer_layer_behind_its_local_depth_only",
       "tests/test_animate.py::test_points_under_a_garment_sheet_go_behind_its_surfels_and_no_others_move")),
    M("sds_guidance_on_conditional", "piece", "guidance/sds.py", "e_hat = eu + self.scale * (ec - eu)",
      "e_hat = ec + self.scale * (ec - eu)",
      ("tests/test_guidance.py::test_sds_gradient_is_w_times_guided_noise_residual",)),
    M("relight_ratio_inverted", "piece", "mesh/relight.py", "ratio = {k: light[k] / learnt[k] for k in clouds}",
      "ratio = {k: learnt[k] / light[k] for k in clouds}",
      ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("relight_normals_of_the_rest_mesh", "piece", "mesh/relight.py",
      "    v = np.asarray(vertices, np.float64)\n    f = binding.faces",
      "    v = np.asarray(binding.vertices, np.float64)\n    f = binding.faces",
      ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("relight_shadows_of_its_own_mesh_only", "piece", "mesh/relight.py", "for m in shadows[k]", "for m in (k,)",
      ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("relight_garment_shades_the_inner_layer", "piece", "mesh/relight.py",
      'SHADOWS = {"inner": ("inner",), "outer": ("inner", "outer")}',
      'SHADOWS = {"inner": ("inner", "outer"), "outer": ("inner", "outer")}',
      ("tests/test_animate.py::test_relit_layers_take_the_shadows_of_the_meshes_named_for_them",)),
    M("relight_inner_layer_does_not_shade_the_garment", "piece", "mesh/relight.py",
      'SHADOWS = {"inner": ("inner",), "outer": ("inner", "outer")}',
      'SHADOWS = {"inner": ("inner",), "outer": ("outer",)}',
      ("tests/test_animate.py::test_relit_layers_take_the_shadows_of_the_meshes_named_for_them",)),
    M("relight_feet_barycentrics_swapped", "piece", "mesh/relight.py", "bary = np.stack([1.0 - u - w, u, w], 1)",
      "bary = np.stack([1.0 - u - w, w, u], 1)",
      ("tests/test_animate.py::test_relit_feet_and_normals_of_surfels_on_a_ball",)),
    M("tryon_garment_lit_as_the_body_garment", "piece", "pipeline/animate.py",
      '"outer": other.capture_light["outer"]}', '"outer": self.capture_light["outer"]}',
      ("tests/test_decompose.py::test_repose_and_tryon_write_scored_poses",)),
    M("relit_dc_without_the_offset", "piece", "surfels.py", "sh[:, 0, :] += (r - 1.0) * 0.5 / SH_C0",
      "sh[:, 0, :] += 0.0", ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("relight_shading_normals_not_turned", "piece", "mesh/relight.py",
      "return np.where((np.einsum(\"ij,ij->i\", z, n) < 0)[:, None], -z, z)", "return z",
      ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("relight_cosines_with_the_mesh_normals", "piece", "mesh/relight.py",
      "points, normals, offset, shading_normals(b, v))", "points, normals, offset, None)",
      ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("stretch_cap_not_applied", "piece", "pipeline/animate.py",
      'out = {"inner": self.inner.deform(vi, top["inner"]), "outer": self.outer.deform(vo, top["outer"]),',
      'out = {"inner": self.inner.deform(vi), "outer": self.outer.deform(vo),',
      ("tests/test_decompose.py::test_reposing_starts_from_where_the_training_posed_the_layers",)),
    M("stretch_cap_from_the_rest_mesh", "piece", "pipeline/animate.py",
      "getattr(self, n).deform(self.skinned[n].vertices)", "getattr(self, n).deform(getattr(self, n).vertices)",
      ("tests/test_decompose.py::test_reposing_starts_from_where_the_training_posed_the_layers",)),
    M("stretch_cap_on_one_tangent", "piece", "mesh/binding.py",
      "ls = mi.Vector2f(dr.minimum(ls.x, top.x), dr.minimum(ls.y, top.y))", "ls = mi.Vector2f(dr.minimum(ls.x, top.x), ls.y)",
      ("tests/test_animate.py::test_bound_surfels_stretch_at_most_to_their_bound",)),
    M("relight_in_the_encoded_colours", "piece", "mesh/relight.py",
      "lit = linear_to_srgb(srgb_to_linear(c) * r)", "lit = c * r",
      ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("relight_gain_of_the_first_channel_for_all", "piece", "mesh/relight.py",
      "gain = np.where(c > 1e-6, lit / np.maximum(c, 1e-6), r)",
      "gain = np.where(c > 1e-6, lit / np.maximum(c, 1e-6), r)[:, :1]",
      ("tests/test_animate.py::test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose",)),
    M("skin_weights_without_the_normal_test", "piece", "mesh/skinning.py",
      ">= np.cos(np.radians(cfg.max_angle)))", ">= -1.0)",
      ("tests/test_animate.py::test_transferred_weights_keep_a_sleeve_off_the_torso_beside_it",)),
    M("skin_weights_not_inpainted", "piece", "mesh/skinning.py",
      "W[u] = spl.splu(L[u][:, u].tocsc()).solve(", "W[u] = W[u] + 0 * spl.splu(L[u][:, u].tocsc()).solve(",
      ("tests/test_animate.py::test_transferred_weights_keep_a_sleeve_off_the_torso_beside_it",)),
    M("lbs_without_the_reference_pose", "piece", "mesh/skinning.py",
      "rest = np.linalg.solve(A0[:, :3, :3], (x - A0[:, :3, 3])[:, :, None])[:, :, 0]", "rest = x",
      ("tests/test_animate.py::test_lbs_moves_a_mesh_between_two_poses_with_its_bones",)),
    M("layers_posed_from_the_canonical_mesh", "piece", "pipeline/animate.py",
      "return SkinnedMesh(Poser(self.grid, self.can.bone_transforms, T_cap).pose_numpy(vertices),",
      "return SkinnedMesh(vertices,",
      ("tests/test_decompose.py::test_reposing_starts_from_where_the_training_posed_the_layers",)),
    M("layers_posed_from_the_canonical_pose_transforms", "piece", "pipeline/animate.py",
      "layer_weights(layer, vertices, faces, self.can, self.grid), T_cap)",
      "layer_weights(layer, vertices, faces, self.can, self.grid), self.can.bone_transforms)",
      ("tests/test_decompose.py::test_reposing_starts_from_where_the_training_posed_the_layers",)),
    M("strided_camera_without_half_pixel", "piece", "render/camera.py",
      "(self.cx - x0 - 0.5) / s + 0.5, (self.cy - y0 - 0.5) / s + 0.5", "(self.cx - x0) / s, (self.cy - y0) / s",
      ("tests/test_train.py::test_a_strided_training_view_is_the_whole_view_at_every_sth_pixel",)),
    M("strided_view_low_pass_of_its_own_pixels", "piece", "render/__init__.py",
      "lowpass_sigma_px=opts.lowpass_sigma_px / camera.lowpass_scale)", "lowpass_sigma_px=opts.lowpass_sigma_px)",
      ("tests/test_train.py::test_a_strided_training_view_is_the_whole_view_at_every_sth_pixel", SCORED_RAYS)),
    M("strided_masks_dilated_at_their_own_size", "piece", "train/stages/layered.py",
      "    if view.source is None:\n        alpha = view.alpha", "    if True:\n        alpha = view.alpha",
      ("tests/test_train.py::test_a_strided_training_view_is_the_whole_view_at_every_sth_pixel",)),
    M("strided_dummy_view_not_rendered", "piece", "train/stages/layered.py",
      "dv = self.dummy_view(it, view)", "dv = view",
      ("tests/test_decompose.py::test_a_strided_dummy_render_gives_the_dummy_terms_on_average",)),
    M("strided_dummy_offset_not_cycling", "piece", "train/stages/layered.py",
      "return view.strided(s, k % s, k // s)", "return view.strided(s, k % s, k % s)",
      ("tests/test_decompose.py::test_a_strided_dummy_render_gives_the_dummy_terms_on_average",)),
    M("supersampled_camera_with_its_own_low_pass", "piece", "render/camera.py",
      "name=self.name, lowpass_scale=self.lowpass_scale / n)", "name=self.name, lowpass_scale=self.lowpass_scale)",
      (SCORED_RAYS,)),
    M("supersampled_camera_centred_half_a_pixel_off", "piece", "render/camera.py",
      "self.cx * n, self.cy * n, self.width * n", "(self.cx + 0.5) * n - 0.5, (self.cy + 0.5) * n - 0.5, self.width * n",
      (SCORED_RAYS,)),
    M("box_average_of_the_wrong_rays", "piece", "render/__init__.py",
      "a.reshape(a.shape[0] // n, n, a.shape[1] // n, n, *a.shape[2:])",
      "a.reshape(n, a.shape[0] // n, a.shape[1] // n, n, *a.shape[2:]).swapaxes(0, 1)", (SCORED_RAYS,)),
)
MITSUBA = (
    M("pixel_centre_at_corner_vs_mitsuba", "camera", "render/camera.py", "px = mi.Float(idx % w) + 0.5",
      "px = mi.Float(idx % w)", check="mitsuba"),
    M("principal_point_mirrored_vs_mitsuba", "camera", "render/camera.py", "(px - op(self.cx)) / op(self.fx)",
      "(px - (self.width - op(self.cx))) / op(self.fx)", check="mitsuba"),
)
MUTANTS = RENDERER + PIECES + MITSUBA


def apply(m: Mutant, dest: Path) -> Path:
    """Copy lgs_mi to ``dest``/lgs_mi and apply the mutant there; returns the copy's root."""
    shutil.copytree(PKG, dest / "lgs_mi", ignore=shutil.ignore_patterns("__pycache__", "weights"))
    w = PKG / "guidance" / "weights"
    if w.exists():
        (dest / "lgs_mi" / "guidance" / "weights").symlink_to(w)
    if m.old:
        f = dest / "lgs_mi" / m.file
        src = f.read_text()
        count = src.count(m.old)
        if count != 1:
            raise ValueError(f"mutant {m.name}: its text occurs {count} times in lgs_mi/{m.file} (need exactly 1)")
        f.write_text(src.replace(m.old, m.new))
    return dest


def _child_mitsuba() -> dict:
    """In the child process: the Mitsuba cross-check; margin = worst depth median error / its tolerance."""
    import lgs_mi

    from .mitsuba_check import run_mitsuba_check
    r = run_mitsuba_check()
    worst = max(r["cameras"].items(), key=lambda kv: kv[1]["depth_median_sigma"])
    return {"margin": worst[1]["depth_median_sigma"] / r["tolerances"]["depth_median_sigma"], "check": "mitsuba",
            "family": worst[0], "where": "depth median", "family_failed": [] if r["pass"] else ["mitsuba"],
            "failed": not r["pass"], "imported": str(Path(lgs_mi.__file__).resolve())}


def _child(families: list) -> dict:
    """In the child process: run the cross-check family by family until a check fails by MARGIN."""
    import lgs_mi
    from lgs_mi import backend

    from . import crosscheck
    from .scenes import FAMILIES
    backend.init()
    if families == ["mitsuba"]:
        return _child_mitsuba()
    where = str(Path(lgs_mi.__file__).resolve())
    best = {"margin": 0.0, "check": "", "family": "", "where": "", "family_failed": [], "imported": where}
    for fam in families:
        r = crosscheck.run_scene(FAMILIES[fam](0), fd_coords=4, seed=0)
        for check, (mg, at) in crosscheck.margins(r).items():
            if mg > best["margin"]:
                best.update(margin=float(mg), check=check, family=fam, where=at)
        ok = crosscheck.check_result(r)
        if not (ok["family"] and ok["visible"]):
            best["family_failed"].append(fam)
        if best["margin"] >= MARGIN:
            break
    return best


def _run_one(m: Mutant, families: list, threads: int, timeout: float) -> dict:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"lgs_mi_mutant_{m.name}_") as tmp:
        root = apply(m, Path(tmp))
        env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   LGS_MI_THREADS=str(threads), OMP_NUM_THREADS=str(threads), PYTHONDONTWRITEBYTECODE="1")
        if m.tests:
            # cwd is the copy (``python -c`` puts it first on sys.path); the wrapper refuses the working tree's lgs_mi
            tests = [str(PKG.parent / t) for t in m.tests]
            code = ("import sys, lgs_mi, pytest; from pathlib import Path; "
                    f"sys.exit(3) if not str(Path(lgs_mi.__file__).resolve()).startswith({str(Path(tmp).resolve())!r}) "
                    f"else sys.exit(pytest.main(['-q', '-x', '-p', 'no:cacheprovider', *{tests!r}]))")
            cmd = [sys.executable, "-c", code]
            cwd = tmp
        else:
            cmd = [sys.executable, "-m", "lgs_mi_validation.mutants", "--child",
                   *(["mitsuba"] if m.check == "mitsuba" else families)]
            cwd = tmp
        try:
            p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"name": m.name, "kind": m.kind, "caught": False, "error": f"timed out after {timeout:.0f} s",
                    "seconds": time.perf_counter() - t0}
    res = {"name": m.name, "kind": m.kind, "seconds": time.perf_counter() - t0}
    if m.tests:
        # pytest: 0 passed, 1 a test failed; anything else (3: the copy was not imported) is a harness error
        res.update(caught=p.returncode == 1, check="pytest", where=m.tests[0].split("::")[-1], margin=None,
                   error=None if p.returncode in (0, 1) else f"exit {p.returncode}: " + (p.stdout + p.stderr)[-800:])
        return res
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        res.update(caught=False, error=(p.stdout + p.stderr)[-1500:])
        return res
    r = json.loads(lines[-1])
    imported = r.pop("imported")
    if not imported.startswith(str(Path(tmp).resolve())):
        res.update(caught=False, error=f"the child imported {imported}, not the mutated copy")
        return res
    # the Mitsuba check has its own pass/fail; the renderer cross-check must fail by MARGIN
    res.update(r, caught=r.pop("failed") if m.check == "mitsuba" else r["margin"] >= MARGIN, error=None)
    return res


def run_mutants(names=None, families=None, jobs: int = 2, threads: int = 1, timeout: float = 600,
                progress=print) -> dict:
    """Run the control and every mutant (or those in ``names``); returns a summary with one row per mutant."""
    from .scenes import FAMILIES
    families = list(families or FAMILIES)
    chosen = [m for m in MUTANTS if not names or m.name in names]
    unknown = set(names or ()) - {m.name for m in MUTANTS}
    if unknown:
        raise ValueError(f"unknown mutants {sorted(unknown)}; see validation/mutants.py")
    t0 = time.perf_counter()
    control = _run_one(Mutant("control", "control", "", "", ""), families, threads, timeout)
    if control.get("error") or control["margin"] > 1.0 or control["family_failed"]:
        raise RuntimeError(f"the unmutated control does not pass the cross-check: {control}")
    rows = []
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as ex:
        for r in ex.map(lambda m: _run_one(m, families, threads, timeout), chosen):
            rows.append(r)
            if progress:
                progress(f"  {r['name']:34s} {'caught' if r['caught'] else 'SURVIVED'}"
                         + (f"  ({r['error'][:200]})" if r.get("error") else ""))
    caught = sum(r["caught"] for r in rows)
    return {"control_margin": control["margin"], "mutants": rows, "caught": caught, "total": len(rows),
            "pass": caught == len(rows), "margin_required": MARGIN, "elapsed_s": time.perf_counter() - t0}


def format_table(s: dict) -> str:
    lines = [f"{'mutant':34s} {'kind':9s} {'caught by':44s} {'margin':>8s}", "-" * 98]
    for r in s["mutants"]:
        if r.get("check") == "pytest":
            by, mg = f"pytest {r['where']}"[:44], "fails"
        elif r.get("check") == "mitsuba":
            by, mg = "lgs-mi validate mitsuba", "fails"
        elif r.get("error"):
            by, mg = "ERROR", "-"
        else:
            by, mg = f"{r['family']} {r['check']} {r['where']}"[:44], f"{r['margin']:8.1f}"
        lines.append(f"{r['name']:34s} {r['kind']:9s} {by:44s} {mg:>8s}{'' if r['caught'] else '  << SURVIVED'}")
    lines.append(f"mutation score: {s['caught']}/{s['total']} caught (margin >= {s['margin_required']:g}x the "
                 f"tolerance; control margin {s['control_margin']:.2f}) in {s['elapsed_s']:.0f} s")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        print(json.dumps(_child(sys.argv[2:])))
