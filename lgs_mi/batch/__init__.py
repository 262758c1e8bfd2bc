"""``lgs-mi batch render|decompose|tryon``: many subjects at once on Ray, one task per subject and step, resumable
per subject and step through the batch folder's manifest.

```
DIR/manifest.json            subject -> input hash, settings hash, per step: state, attempts, seconds, metrics, error
DIR/<subject>/               the subject's output: a dataset, a decomposition run, or a try-on output
DIR/logs/<subject>.log       its progress lines and tracebacks
DIR/summary.txt|html         one row per subject (thumbnails and metrics in the HTML, sortable)
```
``subjects`` reads and checks what to run, ``runner`` submits it and keeps the manifest, ``tasks`` is what a worker
runs, ``summary`` writes the table.
"""
