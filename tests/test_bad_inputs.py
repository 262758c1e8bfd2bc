"""The bad-input corpus: every kind of input the CLI reads, broken the ways users break them.

Each case runs the real command line (``lgs_mi.cli.main``, in this process) and asserts a non-zero exit, a message
that names the input and the problem, no traceback, and that no file outside the command's own output changed
(checksums of the whole case folder before and after).
"""
import hashlib
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lgs_mi.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _run(argv, capsys, watch: Path):
    before = _tree(watch)
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:          # argparse errors
        rc = e.code
    out = capsys.readouterr()
    assert "Traceback" not in out.err + out.out
    assert _tree(watch) == before, "a file outside the command's output changed"
    return rc, out.err + out.out


# ---- datasets -------------------------------------------------------------------------------------------
def _tf(d):
    return json.loads((d / "transforms.json").read_text())


def _set_tf(d, tf):
    (d / "transforms.json").write_text(json.dumps(tf))


def _edit_frame(key, fn, i=2):
    def go(d):
        tf = _tf(d)
        tf["frames"][i][key] = fn(tf["frames"][i][key])
        _set_tf(d, tf)
    return go


def _swap_poses(d):
    tf = _tf(d)
    a, b = tf["frames"][2], tf["frames"][3]
    a["transform_matrix"], b["transform_matrix"] = b["transform_matrix"], a["transform_matrix"]
    _set_tf(d, tf)


def _mask(i=2):
    return lambda d: d / _tf(d)["frames"][i]["mask_path"]


def _image(i=2):
    return lambda d: d / _tf(d)["frames"][i]["file_path"]


def _rewrite_mask(fn):
    def go(d):
        p = _mask()(d)
        Image.fromarray(fn(np.asarray(Image.open(p)))).save(p)
    return go


def _truncate(path_of, keep=0.5):
    def go(d):
        p = path_of(d)
        b = p.read_bytes()
        p.write_bytes(b[:int(len(b) * keep)])
    return go


def _rgb_only(d):
    p = _image()(d)
    Image.open(p).convert("RGB").save(p)


def _drop_key(key):
    def go(d):
        tf = _tf(d)
        del tf["frames"][2][key]
        _set_tf(d, tf)
    return go


def _no_test_frames(d):
    tf = _tf(d)
    tf["test_frames"] = []
    _set_tf(d, tf)


def _other_mask(d):
    tf = _tf(d)
    shutil.copy(d / tf["frames"][5]["mask_path"], d / tf["frames"][2]["mask_path"])


DATASET_CASES = {
    "focal_length_of_one_frame": (_edit_frame("fl_x", lambda v: v * 1.05), r"train frame 2 .*intrinsics"),
    "principal_point_shifted": (_edit_frame("cx", lambda v: v + 2), r"train frame 2 .*intrinsics"),
    "two_poses_swapped": (_swap_poses, r"train frame [23] .*camera disagrees with the scene"),
    "labels_swapped": (_rewrite_mask(lambda m: np.where(m == 1, 2, np.where(m == 2, 1, m)).astype(np.uint8)),
                       r"train frame 2 .*own label"),
    "all_background_mask": (_rewrite_mask(lambda m: np.zeros_like(m)), r"train frame 2 .*all background"),
    "unknown_label": (_rewrite_mask(lambda m: np.where(m == 1, 7, m).astype(np.uint8)), r"labels \[7\] not in labels.json"),
    "mask_of_another_frame": (_other_mask, r"train frame 2 .*(alpha disagree|own label|camera disagrees)"),
    "mask_wrong_size": (_rewrite_mask(lambda m: m[:-4]), r"train frame 2 .*must be one channel of 48x48"),
    "rgb_without_alpha": (_rgb_only, r"train frame 2 .*no alpha channel"),
    "truncated_png": (_truncate(_image()), r"train frame 2 .*image .* cannot be decoded"),
    "truncated_mask": (_truncate(_mask()), r"train frame 2 .*mask .* cannot be decoded"),
    "empty_mask": (_truncate(_mask(), 0.0), r"train frame 2 .*mask .* cannot be decoded"),
    "frame_without_file_path": (_drop_key("file_path"), r"train frame 2: no 'file_path'"),
    "missing_depth": (lambda d: (d / _tf(d)["frames"][2]["depth_path"]).unlink(), r"train frame 2 .*depth .* missing"),
    "truncated_depth": (_truncate(lambda d: d / _tf(d)["frames"][2]["depth_path"]), r"depth .* cannot be read"),
    "no_test_frames": (_no_test_frames, r"transforms.json: 'test_frames' must be a non-empty list"),
    "transforms_not_json": (lambda d: (d / "transforms.json").write_text("{\"w\": 48,"), r"transforms.json: not valid JSON"),
    "labels_without_labels": (lambda d: (d / "labels.json").write_text("{\"layers\": {}}"), r"labels.json: needs 'labels'"),
    "labels_not_integers": (lambda d: (d / "labels.json").write_text("{\"labels\": {\"skin\": 1}}"),
                            r"labels.json: 'labels' keys must be integer"),
    "no_dataset_json": (lambda d: (d / "dataset.json").unlink(), r"missing dataset.json"),
}


@pytest.mark.parametrize("case", sorted(DATASET_CASES))
def test_a_broken_dataset_is_named_by_check_and_refused_by_train(case, tiny_dataset, tmp_path, capsys):
    fn, want = DATASET_CASES[case]
    d = tmp_path / "ds"
    shutil.copytree(tiny_dataset, d)
    fn(d)
    rc, msg = _run(["dataset", "--check", d], capsys, tmp_path)
    assert rc != 0 and __import__("re").search(want, msg), msg
    rc, msg = _run(["train", "stage1", "--data", d, "-o", tmp_path / "run", "--preset", "quick"], capsys, d)
    assert rc == 2 and str(d) in msg, msg
    assert not (tmp_path / "run" / "checkpoint.npz").exists()
