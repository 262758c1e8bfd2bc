"""benchmarks/gpu.py's two pure parts: the slimmed mitsuba wheel keeps exactly the variants and plugins it names
(and a RECORD without the rest), and the cuda-vs-llvm comparison fails on an image or gradient that differs."""
import sys
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import gpu  # noqa: E402


def test_slim_wheel_keeps_named_variants_and_plugins(tmp_path):
    names = ["mitsuba/__init__.py", "mitsuba/libmitsuba.so", "mitsuba/mitsuba_ext.cpython-312-x86_64-linux-gnu.so",
             "mitsuba/mitsuba_alias.cpython-312-x86_64-linux-gnu.so",
             "mitsuba/cuda_ad_rgb.cpython-312-x86_64-linux-gnu.so",
             "mitsuba/cuda_ad_spectral.cpython-312-x86_64-linux-gnu.so",
             "mitsuba/scalar_rgb.cpython-312-x86_64-linux-gnu.so", "mitsuba/plugins/box.so",
             "mitsuba/plugins/volpath.so", "mitsuba/data/srgb.coeff"]
    src, dst = tmp_path / "m.whl", tmp_path / "out.whl"
    with zipfile.ZipFile(src, "w") as z:
        for n in names:
            z.writestr(n, n)
        z.writestr("mitsuba-3.9.1.dist-info/RECORD", "\n".join(f"{n},sha256=x,1" for n in names))
    dropped = gpu.slim_wheel(src, dst, keep=("cuda_ad_rgb",), plugins=("box",))
    assert sorted(dropped) == ["mitsuba/cuda_ad_spectral.cpython-312-x86_64-linux-gnu.so",
                               "mitsuba/plugins/volpath.so", "mitsuba/scalar_rgb.cpython-312-x86_64-linux-gnu.so"]
    with zipfile.ZipFile(dst) as z:
        kept = set(z.namelist())
        record = z.read("mitsuba-3.9.1.dist-info/RECORD").decode()
    assert kept == set(names) - set(dropped) | {"mitsuba-3.9.1.dist-info/RECORD"}
    assert all((n in record) == (n not in dropped) for n in names)


def _results(rng):
    res = {}
    for scene in gpu.SCENES:
        res[f"{scene}/view0/rgb"] = rng.random((32, 32, 3)).astype(np.float32)
        res[f"{scene}/view0/depth"] = rng.random((32, 32, 1)).astype(np.float32)
        res[f"{scene}/grad/means"] = rng.normal(size=300).astype(np.float32)
        res[f"{scene}/hits_per_ray"] = np.float32(3.5)
    res["fit/psnr"] = np.asarray([20.0, 30.0], np.float32)
    res["fit/seconds_per_iteration"] = np.float32(0.5)
    return res


def test_compare_passes_equal_and_fails_on_each_kind_of_difference():
    ref = _results(np.random.default_rng(0))
    rows, ok = gpu.compare(ref, {k: v.copy() for k, v in ref.items()})
    assert ok and all(r["ok"] for r in rows)
    big_spot = np.zeros((32, 32, 3), np.float32)
    big_spot[0, 0] = 0.9                       # 3 of 3,072 values far off: only the rgb PSNR rule sees it
    for key, change in [("opaque/view0/rgb", lambda a: a + np.where(np.arange(32)[:, None, None] < 2, 0.01, 0)),
                        ("translucent/view0/rgb", lambda a: a + big_spot),
                        ("translucent/view0/depth", lambda a: a + 0.003),
                        ("opaque/grad/means", lambda a: a * 1.05),
                        ("translucent/hits_per_ray", lambda a: a * 1.02),
                        ("fit/psnr", lambda a: a - 1.0)]:
        new = {k: v.copy() for k, v in ref.items()}
        new[key] = np.asarray(change(new[key]), np.float32)
        rows, ok = gpu.compare(ref, new)
        assert not ok, key
        assert [r["key"] for r in rows if not r["ok"]] == [key.replace("fit/psnr", "fit/final_psnr_db")], key
