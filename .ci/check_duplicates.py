"""Fail if more than MAX_PAIRS pairs of places in lqmpc/ share six or more lines.

Runs pylint's ``duplicate-code`` check (R0801, ``min-similarity-lines = 6``; comments,
docstrings, imports and signatures ignored, pylint's defaults) and counts the pairs.
"""

import subprocess
import sys

MAX_PAIRS = 5

out = subprocess.run(
    [sys.executable, "-m", "pylint", "--disable=all", "--enable=duplicate-code",
     "--min-similarity-lines=6", "lqmpc"],
    capture_output=True, text=True, check=False,
).stdout
pairs = out.count("R0801")
print(out.strip() or "no duplicate code")
print(f"{pairs} pair(s) of places share ≥ 6 lines (at most {MAX_PAIRS})")
sys.exit(0 if pairs <= MAX_PAIRS else 1)
