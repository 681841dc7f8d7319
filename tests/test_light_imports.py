"""Commands that only read metadata stay light (issue 28): planning, ``status``, ``--dry-run``,
``plan`` and ``verify`` read LeRobot v3.0 metadata with pyarrow and never import lerobot,
torch or a tokenizer; the decoders (PyAV, Pillow) are imported by the units that decode.

Checked on what a process has imported (``sys.modules``), never on a time. (``verify`` may
import pandas: pyarrow itself imports it the first time it converts Python or NumPy values
to an Arrow array, which verify's Arrow comparisons do.)"""

import json
import subprocess
import sys

HEAVY = ("torch", "lerobot", "transformers", "datasets", "pandas", "torchvision", "av", "PIL")

CHILD = """
import json, sys
from focal_prep.cli import main
out = []
for argv in json.loads(sys.argv[1]):
    code = main(argv)
    out.append({"argv": argv[0], "code": code, "heavy": sorted(m for m in HEAVY if m in sys.modules)})
print("RESULT " + json.dumps(out))
"""


def test_metadata_commands_import_neither_lerobot_nor_torch(demo_release):
    cfg, rel = demo_release  # a finished run: the file-hash cache is warm, as on every plan after the first
    commands = [["run", str(cfg), "--dry-run"], ["status", str(cfg)], ["plan", str(cfg), "--json"], ["verify", str(rel), "--config", str(cfg)]]
    p = subprocess.run([sys.executable, "-c", f"HEAVY = {HEAVY!r}\n" + CHILD, json.dumps(commands)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    results = json.loads(next(line for line in p.stdout.splitlines() if line.startswith("RESULT "))[7:])
    assert [r["code"] for r in results] == [0, 0, 0, 0], (results, p.stderr[-2000:])
    for r in results:  # cumulative: the first command that imports a heavy module is named
        heavy = [m for m in r["heavy"] if not (r["argv"] == "verify" and m == "pandas")]
        assert heavy == [], f"`focal-prep {r['argv']}` imported {heavy}"
