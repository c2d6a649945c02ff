"""scripts/roofline.py end to end at a tiny size: every row is written, with finite times
and a model that counts something (its crash on the GPU in session 17 was found by the
device call, not by CI)."""

import importlib.util
import json
import math
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "roofline.py")


def test_roofline_writes_every_row(tmp_path):
  spec = importlib.util.spec_from_file_location("roofline", SCRIPT)
  module = importlib.util.module_from_spec(spec)
  sys.modules["roofline"] = module  # its dataclasses look their module up
  spec.loader.exec_module(module)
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
