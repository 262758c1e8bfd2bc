"""``lgs-mi batch`` on a local Ray with 2 workers: a subject's failure stays its own, a rerun finishes only what is
missing, a worker killed mid-stage is retried and resumes from its checkpoint, and a batch's outputs are the
single-subject commands' to the bit."""
import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest
from conftest import decompose_overrides, write_4d_dress_take

PACKAGE = Path(__file__).resolve().parents[1] / "lgs_mi"
SAME = ("layers/composite_canonical.ply", "layers/inner_mesh.ply", "layers/outer_mesh.ply",
        "stage1/surfels_canonical.ply", "stage2/inner_canonical.ply", "stage3/outer_canonical.ply",
        "stage4/outer_canonical.ply")


def _kill_when_checkpointed(out: Path, name: str, step: str, killed: list, stop: threading.Event):
    """SIGKILL the worker running ``step`` of ``name`` once that step has written its first checkpoint."""
    marker, ckpt = out / ".tasks" / f"{name}.{step}.json", out / name / step / "checkpoint.npz"
    while not stop.is_set():
        if ckpt.is_file() and marker.is_file():
            pid = json.loads(marker.read_text())["pid"]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.02)


@pytest.fixture(scope="module")
def batch(tiny_dataset, tmp_path_factory):
    """Three subjects of the tiny dataset: ``a`` (its worker killed in stage 1), ``b``, and ``bad`` whose stage 2
    prior weights are a damaged file."""
    from lgs_mi.batch.runner import BatchOptions, run_batch
    from lgs_mi.batch.subjects import decompose_subjects
    root = tmp_path_factory.mktemp("batch")
    weights = root / "prior.safetensors"
    weights.write_bytes(b"not a safetensors file")
    (root / "subjects.yaml").write_text(json.dumps({"subjects": [
        {"data": str(tiny_dataset), "name": "a"}, {"data": str(tiny_dataset), "name": "b"},
        {"data": str(tiny_dataset), "name": "bad", "set": ["stage2.guidance.prior=embedded",
                                                           f"stage2.guidance.embedded_path={weights}"]}]}))
    subs = decompose_subjects([root / "subjects.yaml"], "quick", decompose_overrides())
    out = root / "out"
    killed, lines, stop = [], [], threading.Event()
    killer = threading.Thread(target=_kill_when_checkpointed, args=(out, "a", "stage1", killed, stop), daemon=True)
    killer.start()
    opts = BatchOptions(workers=2, retries=2, progress_every=5.0)
    s = run_batch("decompose", subs, out, opts, progress=lines.append)
    stop.set()
    killer.join(timeout=5)
    return {"root": root, "out": out, "subjects": subs, "opts": opts, "summary": s, "lines": lines,
            "killed": killed, "weights": weights, "manifest": _manifest(out)}


def _manifest(out):
    return json.loads((out / "manifest.json").read_text())["subjects"]


def test_a_failing_subject_fails_alone_and_the_manifest_says_why(batch):
    out, m = batch["out"], batch["manifest"]
    assert batch["summary"]["states"] == {"done": 2, "failed": 1}, batch["lines"]
    for name in ("a", "b"):
        assert all(r["state"] == "done" for r in m[name]["steps"].values()), m[name]
    bad = m["bad"]["steps"]
    assert [bad[s]["state"] for s in ("stage1", "mesh", "stage2", "stage3", "stage4", "layers")] == \
        ["done", "done", "failed", "skipped", "skipped", "skipped"]
    assert str(batch["weights"]) in bad["stage2"]["error"] and "safetensors" in bad["stage2"]["error"]
    assert "Traceback" in (out / "logs" / "bad.log").read_text()
    text = (out / "summary.txt").read_text()
    assert "failed (stage2)" in text and text.count("\n") == 4
    assert (out / "summary.html").is_file()


def test_a_killed_worker_is_retried_and_resumes_from_its_checkpoint(batch):
    assert batch["killed"], "the killer never saw a's stage-1 checkpoint"
    rec = batch["manifest"]["a"]["steps"]["stage1"]
    assert rec["state"] == "done" and rec["attempts"] == 2 and rec["resumed_after_worker_death"] == 1
    log = (batch["out"] / "logs" / "a.log").read_text()
    assert f"pid {batch['killed'][0]}" in log and "stage1 (resumed from its checkpoint)" in log
    assert not list((batch["out"] / ".tasks").iterdir()) and not (batch["out"] / ".lock").exists()


def test_batch_outputs_are_the_single_commands_to_the_bit(batch, decomposed):
    """``a`` (killed and resumed) and ``b`` equal ``run_decompose`` of the same dataset and settings."""
    run, m = decomposed
    for name in ("a", "b"):
        for f in SAME:
            assert (batch["out"] / name / f).read_bytes() == (run / f).read_bytes(), (name, f)
        mb = json.loads((batch["out"] / name / "metrics.json").read_text())
        assert mb["composite"] == m["composite"] and mb["layers"] == m["layers"]


def test_the_summary_page_shows_every_thumbnail_and_sorts_by_a_column(batch, browser):
    page = browser.new_page()
    problems = []
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.goto((batch["out"] / "summary.html").resolve().as_uri())
    page.wait_for_load_state("load")
    imgs = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
    assert len(imgs) == 3 and all(imgs) and not problems, (imgs, problems)
    col = lambda: page.eval_on_selector_all("#t tbody tr", "rs => rs.map(r => r.children[1].textContent)")
    assert col() == ["a", "b", "bad"]
    page.click("th:has-text('subject')")
    assert col() == ["bad", "b", "a"]
    page.click("th:has-text('subject')")
    assert col() == ["a", "b", "bad"]
    page.close()


def test_a_rerun_after_the_fix_runs_only_the_missing_steps(batch):
    from lgs_mi.batch.runner import run_batch
    out = batch["out"]
    before = batch["manifest"]
    shutil.copy(PACKAGE / "guidance" / "weights" / "embedded_prior.safetensors", batch["weights"])
    lines = []
    s = run_batch("decompose", batch["subjects"], out, batch["opts"], progress=lines.append)
    assert "4 steps to run (14 finished before, skipped)" in lines[0], lines[0]
    assert s["states"] == {"done": 3}
    after = _manifest(out)
    for name in ("a", "b"):
        assert after[name]["steps"] == before[name]["steps"]
    bad = after["bad"]["steps"]
    assert bad["stage1"] == before["bad"]["steps"]["stage1"] and bad["mesh"] == before["bad"]["steps"]["mesh"]
    assert bad["stage2"]["state"] == "done" and bad["stage2"]["attempts"] == 2 and bad["stage2"]["error"] is None
    assert bad["layers"]["state"] == "done" and before["bad"]["steps"]["layers"]["error"] == \
        "an earlier step failed (stage2)"
    # a third call has nothing to do and does not start Ray
    lines = []
    run_batch("decompose", batch["subjects"], out, batch["opts"], progress=lines.append)
    assert lines == [f"[batch] decompose: 3 subjects, 0 steps to run (18 finished before, skipped); manifest "
                     f"{out / 'manifest.json'}"]


def test_batch_tryon_dresses_every_body_in_every_other_garment(batch):
    from lgs_mi.batch.runner import run_batch
    from lgs_mi.batch.subjects import tryon_subjects
    a, b = batch["out"] / "a", batch["out"] / "b"
    subs = tryon_subjects([a, b], [a, b], [], views=2, gifs=False)
    assert [s.name for s in subs] == ["a+b", "b+a"]          # not a run with itself
    with pytest.raises(ValueError, match="not a decomposition run"):
        tryon_subjects([a], [batch["root"]], [], 2, False)
    # a batch folder stands for its finished runs (all three, after the rerun's fix)
    assert [s.name for s in tryon_subjects([batch["out"]], [batch["out"]], [], 2, False)] == \
        ["a+b", "a+bad", "b+a", "b+bad", "bad+a", "bad+b"]
    out = batch["root"] / "tryon"
    s = run_batch("tryon", subs, out, batch["opts"], progress=lambda *x: None)
    assert s["states"] == {"done": 2}
    # a and b are the same decomposition, so either way round the dressed layers are the same bits
    assert (out / "a+b" / "capture" / "composite_posed.ply").read_bytes() == \
        (out / "b+a" / "capture" / "composite_posed.ply").read_bytes()
    assert "capture masked PSNR" in (out / "summary.txt").read_text()
    assert "capture/test_000.png" in (out / "summary.html").read_text()


def test_the_manifest_reruns_what_changed_or_went_missing_and_bad_lists_stop_before_ray(batch, tmp_path):
    from lgs_mi.batch.manifest import Manifest
    from lgs_mi.batch.subjects import decompose_subjects
    m = Manifest(tmp_path / "manifest.json", "decompose")
    steps, on_disk = ("stage1", "mesh", "stage2"), {"stage1", "mesh", "stage2"}
    has = lambda st: st in on_disk
    assert m.register("x", "src", ("h1", "t1"), "s1", steps, has) == (list(steps), False)
    for st in steps:
        m.update("x", st, state="done")
    assert m.register("x", "src", ("h1", "t1"), "s1", steps, has) == ([], False)
    on_disk.discard("mesh")                    # its output went missing: it and every later step run again
    assert m.register("x", "src", ("h1", "t1"), "s1", steps, has) == (["mesh", "stage2"], False)
    assert m.register("x", "src", ("h2", "t2"), "s1", steps, has) == (list(steps), True)     # another dataset
    m.save()
    with pytest.raises(ValueError, match="a batch of kind 'decompose', not 'render'"):
        Manifest(tmp_path / "manifest.json", "render")
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(ValueError, match="manifest.json: not a readable batch manifest"):
        Manifest(tmp_path / "manifest.json", "decompose")
    y = tmp_path / "subjects.yaml"
    y.write_text("subjects:\n  - {data: nowhere, name: x}\n")
    with pytest.raises(ValueError, match=r"subjects\[0\]: dataset folder .*nowhere does not exist"):
        decompose_subjects([y], "quick")
    a, b = batch["out"] / "a", batch["out"] / "b"
    y.write_text(f"subjects:\n  - {{data: {a}, name: x, set: [stage2.nonsense=1]}}\n")
    with pytest.raises(ValueError, match=r"subjects\[0\] \(x\).*nonsense"):
        decompose_subjects([y], "quick")
    y.write_text(f"subjects:\n  - {{data: {a}, name: x}}\n  - {{data: {b}, name: x}}\n")
    with pytest.raises(ValueError, match="two subjects are named 'x'"):
        decompose_subjects([y], "quick")
    for bad in ("logs", "summary.html", ".hidden", "..", "x.partial"):
        y.write_text(f"subjects:\n  - {{data: {a}, name: '{bad}'}}\n")
        with pytest.raises(ValueError, match="batch folder's own names"):
            decompose_subjects([y], "quick")
    # the order of --set values is not a change of settings
    s1 = decompose_subjects([a], "quick", ["stage1.iterations=9", "stage2.iterations=7"])[0]
    s2 = decompose_subjects([a], "quick", ["stage2.iterations=7", "stage1.iterations=9"])[0]
    from lgs_mi.batch.manifest import settings_hash
    assert settings_hash(s1.settings) == settings_hash(s2.settings)


def test_batch_render_makes_the_datasets_the_dataset_command_makes(tmp_path):
    """Scene specs and a variation file through the CLI; the base scene's dataset equals ``lgs-mi dataset``'s."""
    from lgs_mi.batch.subjects import render_subjects
    from lgs_mi.cli import main
    scenes = Path(__file__).resolve().parents[1] / "scenes"
    var = tmp_path / "vary.yaml"
    var.write_text(f"base: {scenes / 'tiny.yaml'}\nvary:\n  subject.skin_tone: [0.2, 0.6]\n")
    subs = render_subjects([scenes / "tiny.yaml", var], 48, "lit", "z")
    assert [s.name for s in subs] == ["tiny", "tiny-skin_tone0", "tiny-skin_tone1"]
    assert subs[2].job["spec"]["subject"]["skin_tone"] == 0.6
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"base: {scenes / 'tiny.yaml'}\nvary:\n  subject.skin_tone: [0.2, 7]\n")
    with pytest.raises(ValueError, match="tiny-skin_tone1.*skin_tone"):
        render_subjects([bad], 48, "lit", "z")
    out = tmp_path / "out"
    assert main(["batch", "render", str(scenes / "tiny.yaml"), str(var), "-o", str(out), "--res", "48",
                 "--workers", "2"]) == 0
    assert main(["dataset", str(scenes / "tiny.yaml"), "-o", str(tmp_path / "direct"), "--res", "48"]) == 0
    ims = sorted((tmp_path / "direct" / "images").glob("*.png"))
    assert ims and all((out / "tiny" / "images" / p.name).read_bytes() == p.read_bytes() for p in ims)
    for name in ("tiny-skin_tone0", "tiny-skin_tone1"):
        assert json.loads((out / name / "dataset.json").read_text())["spec"]["name"] == name
    m = json.loads((out / "manifest.json").read_text())["subjects"]
    assert all(s["steps"]["dataset"]["state"] == "done" for s in m.values())
    assert 'contact_sheet.png' in (out / "summary.html").read_text()
    # the next batch takes this one's folder; a changed setting renders that subject again, its old dataset kept
    from lgs_mi.batch.subjects import decompose_subjects
    assert [s.name for s in decompose_subjects([out], "quick")] == ["tiny", "tiny-skin_tone0", "tiny-skin_tone1"]
    before = (out / "tiny" / "images" / ims[0].name).read_bytes()
    assert main(["batch", "render", str(scenes / "tiny.yaml"), "-o", str(out), "--res", "48", "--shading", "albedo",
                 "--workers", "2"]) == 0
    assert (out / "tiny.old-1" / "images" / ims[0].name).read_bytes() == before
    assert (out / "tiny" / "images" / ims[0].name).read_bytes() != before
    assert json.loads((out / "tiny" / "dataset.json").read_text())["shading"] == "albedo"
    text = (out / "summary.txt").read_text()
    assert text.count("\n") == 2 and "skin_tone" not in text          # this call's subjects only


def test_batch_render_finds_every_frame_of_a_4d_dress_collection(tmp_path):
    """A 4D-DRESS root, a take folder or a frame's pickle: the same subject, named subject-outfit-take-frame, its
    hash covering the labels, atlas and take rotation; the take's SMPL body-model PLYs are not taken for scans."""
    import pickle

    import numpy as np

    from lgs_mi.batch.subjects import render_subjects
    pkl = write_4d_dress_take(tmp_path / "4D-DRESS")
    take = pkl.parent.parent
    pickle.dump({"vertices": np.zeros((3, 3)), "faces": np.array([[0, 1, 2]])},
                open(take / "Meshes_pkl" / "mesh-f00012.pkl", "wb"))       # on disk but not in basic_info's list
    for inp in (tmp_path / "4D-DRESS", take, pkl):
        subs = render_subjects([inp], 32, "lit", "z")
        assert [s.name for s in subs] == ["00122-Outer-Take9-f00011"], inp
        assert sorted(Path(f).name for f in subs[0].inputs) == ["atlas-f00011.pkl", "basic_info.pkl",
                                                                  "label-f00011.pkl", "mesh-f00011.pkl"]
    pickle.dump({"scan_frames": ["00011", "00013"]}, open(take / "basic_info.pkl", "wb"))
    with pytest.raises(ValueError, match="scan_frames lists 1 frame.*00013"):
        render_subjects([take], 32, "lit", "z")


def test_the_progress_line_counts_skipped_steps_apart_from_failures():
    from lgs_mi.batch.runner import _Progress
    p = _Progress(total=5, slots=2)
    p.done("stage1", {"step": "stage1", "seconds": 10.0, "attempt": 1, "metrics": {}})
    p.done("stage2", {"step": "stage2", "error": "ValueError: bad", "attempt": 3})
    p.done("stage3", {"step": "stage3", "skipped": "an earlier step failed (stage2)"})
    line = p.line(["stage1", "stage1"], running=1)
    assert line.startswith("[batch] 1/5 steps done, 1 running, 1 failed, 1 skipped, 1 waiting;"), line
    assert line.endswith(", ~0m10s left"), line       # two stage-1 steps of 10 s left over 2 slots


def test_a_task_asking_more_than_the_cluster_holds_is_refused_not_left_waiting(tmp_path):
    """--gpus-per-task 1 on a machine without GPUs (or more CPUs per task than a node has) would leave every task
    pending for ever; the batch stops with the reason as soon as its own Ray is up."""
    from lgs_mi.batch.runner import BatchOptions, run_batch
    from lgs_mi.batch.subjects import render_subjects
    subs = render_subjects([Path(__file__).resolve().parents[1] / "scenes" / "tiny.yaml"], 32, "lit", "z")
    with pytest.raises(ValueError, match=r"--gpus-per-task 1000 but the largest node has \d+ GPUs"):   # any runner
        run_batch("render", subs, tmp_path / "b", BatchOptions(gpus_per_task=1000, workers=2),
                  progress=lambda *a: None)
    with pytest.raises(ValueError, match=r"--cpus-per-task 3 but the largest node has 2 CPUs"):
        run_batch("render", subs, tmp_path / "b", BatchOptions(cpus_per_task=3, workers=2), progress=lambda *a: None)
    import ray
    assert not ray.is_initialized()
