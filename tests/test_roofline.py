"""scripts/bench/roofline.py end to end at a tiny size: every row is written, with finite times
and a model that counts something (its crash on the GPU in session 17 was found by the
device call, not by CI)."""

import importlib.util
import json
import math
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.bench.roofline"  # run as python -m MODULE from ROOT


def test_roofline_writes_every_row(tmp_path):
  module = importlib.import_module(MODULE)
  out = tmp_path / "roofline.json"
  module.main(["--dofs", "2", "--capacity", "64", "--samples", "400", "--repeats", "1", "--max-seconds", "0.2",
               "--cross-precisions", "high", "--json", str(out)])
  result = json.loads(out.read_text())
  rows = result["rows"]
  learners = {r["learner"] for r in rows}
  assert {"all", "KDPP", "KLSPI", "KLSPE"} <= learners
  operations = [r["operation"] for r in rows]
  assert any(op.startswith("cross term at 'high'") for op in operations)
  assert sum(op.startswith("fit (one whole iteration") for op in operations) == 3
  for r in rows:
    assert math.isfinite(r["measured_s"]) and r["measured_s"] > 0, r
    assert r["gflop"] > 0 or r["gb"] > 0, r
  assert result["ceilings_end"] is not None
