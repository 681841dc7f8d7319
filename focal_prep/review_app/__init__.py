"""``focal-prep review CONFIG --serve``: the review page, a small local web app.

- ``session.py``: what the pages show, read from the run's folders (the annotate and masks
  stages' unit outputs, never recomputed; the review file; the task manifest; ground truth),
  decisions written to the review file, the dry-run plan after one, the run that applies it.
- ``media.py``: the frame strip (each view of an episode decoded once into small JPEGs, cached
  under ``<output_root>/review/strips/``) and the entity masks as bit-packed planes.
- ``server.py``: the Starlette app and its guard (loopback by default; a token for any other
  address), served by uvicorn.
- ``static/``: the page itself, plain HTML, CSS and JavaScript (no build step).

Nothing here is an annotator backend: it is a tool over the review file that the annotate stage
reads (``focal_prep.annotators.review``).
"""
