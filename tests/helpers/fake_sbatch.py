#!/usr/bin/env python3
"""A stand-in for Slurm's `sbatch` (tests only): runs the `--wrap` command at once, once per index
of `--array=A-B` with SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT set, and prints a job id as
`--parsable` does. Jobs run in submission order, so a `--dependency=afterok:...` holds; a failing
task fails the submission, as afterok would keep the dependent job from starting."""

import os
import subprocess
import sys
from pathlib import Path

counter = Path(os.environ.get("FAKE_SBATCH_COUNTER", "fake_sbatch.jobs"))
job = int(counter.read_text()) + 1 if counter.exists() else 1000
counter.write_text(str(job))
args = sys.argv[1:]
wrap = args[args.index("--wrap") + 1]
array = next((a.split("=", 1)[1] for a in args if a.startswith("--array=")), None)
indices = [None]
if array:
    lo, hi = (int(v) for v in array.split("-"))
    indices = list(range(lo, hi + 1))
for i in indices:
    env = dict(os.environ, SLURM_JOB_ID=str(job))
    if i is not None:
        env.update(SLURM_ARRAY_TASK_ID=str(i), SLURM_ARRAY_TASK_COUNT=str(len(indices)))
    r = subprocess.run(["bash", "-c", wrap], env=env, check=False)
    if r.returncode:
        sys.exit(f"sbatch (fake): job {job} task {i} exited {r.returncode}")
print(job)
