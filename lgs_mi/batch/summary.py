"""The batch summary: ``DIR/summary.txt`` (a table, one row per subject) and ``DIR/summary.html`` (the same rows with
a thumbnail each, sortable by any column with a click on its header)."""
from __future__ import annotations

import html
import json
from pathlib import Path

COLUMNS = {   # kind -> (column, the step whose metrics hold it, metric key, format)
    "decompose": [("stage 1 PSNR", "stage1", "psnr", "{:.2f}"), ("recomposition PSNR", "layers", "psnr", "{:.2f}"),
                  ("masked", "layers", "psnr_masked", "{:.2f}"),
                  ("inner hidden PSNR", "layers", "inner_psnr_hidden", "{:.2f}"),
                  ("outer IoU", "layers", "outer_iou", "{:.3f}"),
                  ("body under garment (mm)", "layers", "body_under_garment_mm", "{:.1f}")],
    "render": [("views", "dataset", "views", "{}"), ("resolution", "dataset", "resolution", "{}")],
    "tryon": [],
}


def _thumbnail(kind: str, sub: Path) -> Path | None:
    pats = {"decompose": ["eval/layers_test_*.png", "stage1/eval/test_*.png"], "render": ["contact_sheet.png"],
            "tryon": ["capture/test_000.png", "*/test_000.png"]}[kind]
    for pat in pats:
        hits = sorted(sub.glob(pat))
        if hits:
            return hits[0]
    return None


def rows(out: Path, manifest, kind: str, names) -> list:
    table = []
    for name in names:
        steps = manifest.subjects[name]["steps"]
        metrics = {k: v for r in steps.values() for k, v in (r.get("metrics") or {}).items()} if kind == "tryon" else {}
        row = {"subject": name, "state": manifest.state(name),
               "seconds": sum(r.get("seconds") or 0 for r in steps.values()),
               "attempts": sum(r.get("attempts", 0) for r in steps.values()),
               "error": next((f"{st}: {r['error']}" for st, r in steps.items() if r["state"] == "failed"), "")}
        for col, step, key, _ in COLUMNS[kind]:
            row[col] = (steps.get(step, {}).get("metrics") or {}).get(key)
        for pose, v in metrics.items():
            row[f"{pose} masked PSNR"] = v
        row["thumbnail"] = _thumbnail(kind, out / name)
        table.append(row)
    return table


def _cell(v, fmt="{}"):
    if v is None:
        return "—"
    if isinstance(v, float):
        return fmt.format(v) if fmt != "{}" else f"{v:.2f}"
    return str(v)


def write_summary(out: Path, manifest, kind: str, names) -> dict:
    """The table of the subjects ``names`` (this call's; the manifest may hold others from earlier calls)."""
    table = rows(out, manifest, kind, names)
    fmts = {c: f for c, _, _, f in COLUMNS[kind]}
    cols = ["subject", "state", "seconds", "attempts"] + [c for c in dict.fromkeys(k for r in table for k in r)
                                                          if c not in ("subject", "state", "seconds", "attempts",
                                                                       "error", "thumbnail")] + ["error"]
    text = [cols] + [[_cell(r.get(c), fmts.get(c, "{:.0f}" if c == "seconds" else "{}")) for c in cols]
                     for r in table]
    widths = [max(len(line[i]) for line in text) for i in range(len(cols))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(line, widths)).rstrip() for line in text]
    (out / "summary.txt").write_text("\n".join(lines) + "\n")
    head = "".join(f"<th onclick='sortBy({i + 1})'>{html.escape(c)}</th>" for i, c in enumerate(cols))
    body = []
    for r in table:
        th = r["thumbnail"]
        img = f"<img src='{html.escape(str(th.relative_to(out)))}' height=96>" if th else ""
        cells = "".join(f"<td data-v='{html.escape(str(r.get(c) if r.get(c) is not None else ''))}'>"
                        f"{html.escape(_cell(r.get(c), fmts.get(c, '{:.0f}' if c == 'seconds' else '{}')))}</td>"
                        for c in cols)
        body.append(f"<tr><td>{img}</td>{cells}</tr>")
    counts = {}
    for r in table:
        counts[r["state"].split(" ")[0]] = counts.get(r["state"].split(" ")[0], 0) + 1
    (out / "summary.html").write_text(f"""<!doctype html><html><head><meta charset="utf-8">
<title>lgs-mi batch {kind}: {html.escape(out.name)}</title>
<style>body{{font-family:sans-serif}} table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:4px}}
th{{cursor:pointer;background:#eee}}</style></head><body>
<h2>lgs-mi batch {kind}: {html.escape(out.name)}</h2>
<p>{len(table)} subjects: {html.escape(json.dumps(counts))}. Click a column header to sort.</p>
<table id="t"><thead><tr><th></th>{head}</tr></thead><tbody>
{chr(10).join(body)}
</tbody></table>
<script>
let dir = 1;
function sortBy(i) {{
  const tb = document.querySelector('#t tbody');
  const key = r => r.children[i].dataset.v;
  const rs = Array.from(tb.rows);
  dir = -dir;
  rs.sort((a, b) => {{
    const x = key(a), y = key(b), nx = parseFloat(x), ny = parseFloat(y);
    return dir * ((!isNaN(nx) && !isNaN(ny)) ? nx - ny : x.localeCompare(y));
  }});
  rs.forEach(r => tb.appendChild(r));
}}
</script></body></html>
""")
    return {"subjects": len(table), "states": counts, "rows": [{k: v for k, v in r.items() if k != "thumbnail"}
                                                                for r in table],
            "summary": str(out / "summary.html")}
