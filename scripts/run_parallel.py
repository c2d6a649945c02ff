"""Several programs on one GPU at once, each in its own process with its own memory cap.

Compiling a study's program takes minutes on the card's host and uses its CPU, not the
GPU, so programs of different n compiled side by side cost the device call one compile
instead of several. Each job is a line of the jobs file:

  NAME GIB TIMEOUT_S COMMAND...

A job starts (in file order) once its GIB fits beside the running jobs' (in 0.94 of the
card's memory, read from nvidia-smi); its process gets XLA_PYTHON_CLIENT_MEM_FRACTION =
GIB / the card's memory without preallocation, so the jobs cannot take each other's
memory (and JOB_GIB = GIB, for a job that sizes its batches itself). Its output goes to LOGS/NAME.log; a job still running after TIMEOUT_S is killed.
No job starts later than --start-deadline seconds after the launcher did. Every
--tar-every seconds (and at the end) RES is tarred to TAR, so a call cut short still
returns what had finished.

  python3 scripts/run_parallel.py --jobs scripts/studies/ch5_relative_a.jobs --res /tmp/res --tar $OUT/res.tar
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import tarfile
import time


def card_gib() -> float:
  out = subprocess.run(["nvidia-smi", "--query-gpu=memory.total", "--format=csv,noheader,nounits"],
                       capture_output=True, text=True, check=True).stdout
  return float(out.split()[0]) / 1024.0


def tar(res: str, path: str) -> None:
  tmp = path + ".part"
  with tarfile.open(tmp, "w") as t:
    t.add(res, arcname=os.path.basename(res.rstrip("/")))
  os.replace(tmp, path)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--jobs", required=True)
  p.add_argument("--res", required=True, help="results folder (tarred)")
  p.add_argument("--tar", required=True)
  p.add_argument("--start-deadline", type=float, default=300.0)
  p.add_argument("--tar-every", type=float, default=30.0)
  p.add_argument("--card-gib", type=float, default=None, help="the card's memory (default: nvidia-smi)")
  p.add_argument("--planned-for", type=float, default=None,
                 help="the card memory (GiB) the jobs' GIB were planned for: on a larger card every GIB grows in proportion")
  args = p.parse_args(argv)
  t0 = time.time()
  say = lambda msg: print(f"[{time.time() - t0:5.0f}s] {msg}", flush=True)  # noqa: E731
  total = args.card_gib or card_gib()
  logs = os.path.join(args.res, "logs")
  os.makedirs(logs, exist_ok=True)
  queue = []
  for line in open(args.jobs):
    line = line.strip()
    if line and not line.startswith("#"):
      name, gib, timeout, command = line.split(None, 3)
      scale = total / args.planned_for if args.planned_for and total > args.planned_for else 1.0
      queue.append((name, float(gib) * scale, float(timeout), os.path.expandvars(command)))
  say(f"card {total:.1f} GiB; {len(queue)} jobs")
  running, last_tar = {}, time.time()

  def stop(signum, frame):  # the caller's timeout: end every job (they run in sessions of their own)
    for proc, *_ in running.values():
      try:
        os.killpg(proc.pid, signal.SIGKILL)
      except ProcessLookupError:
        pass
    tar(args.res, args.tar)
    sys.exit(124)

  signal.signal(signal.SIGTERM, stop)
  while queue or running:
    for name, (proc, gib, start, timeout, log) in list(running.items()):
      if proc.poll() is not None:
        say(f"{name} ended rc={proc.returncode} after {time.time() - start:.0f}s")
        log.close()
        del running[name]
      elif time.time() - start > timeout:
        say(f"{name} killed at its {timeout:.0f}s limit")
        os.killpg(proc.pid, signal.SIGTERM)
        try:
          proc.wait(10)
        except subprocess.TimeoutExpired:
          os.killpg(proc.pid, signal.SIGKILL)
    while queue:
      name, gib, timeout, command = queue[0]
      if time.time() - t0 > args.start_deadline:
        say(f"{name} not started: past the start deadline")
        queue.pop(0)
        continue
      if sum(r[1] for r in running.values()) + gib > 0.94 * total:
        break
      queue.pop(0)
      env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", JOB_GIB=f"{gib:g}",
                 XLA_PYTHON_CLIENT_MEM_FRACTION=f"{min(0.95, gib / total):.3f}")
      log = open(os.path.join(logs, f"{name}.log"), "w")
      proc = subprocess.Popen(shlex.split(command), env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
      running[name] = (proc, gib, time.time(), timeout, log)
      say(f"{name} started ({gib:g} GiB): {command}")
    if time.time() - last_tar > args.tar_every:
      tar(args.res, args.tar)
      last_tar = time.time()
    time.sleep(2.0)
  tar(args.res, args.tar)
  say("all jobs done")


if __name__ == "__main__":
  sys.exit(main())
