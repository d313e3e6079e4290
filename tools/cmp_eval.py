#!/usr/bin/env python3
"""Paired comparison of two `trackvla eval --jsonl` files over the same seeds.

Usage: tools/cmp_eval.py A.jsonl B.jsonl

Prints each file's SR / TR / ends, the episodes only A or only B succeeded
in with the two-sided sign-test p-value, and A's TR minus B's paired by
episode (mean ± standard error, t). Standard library only (analysis aid,
not used by CI).
"""
import json
import math
import sys
from collections import Counter


def load(path):
    rows = {}
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                r = json.loads(line)
                rows[(r["task"], r["seed"])] = r
    return rows


def sign_p(a, b):
    """Two-sided exact binomial p for a successes against b, p = 1/2."""
    n = a + b
    if n == 0:
        return 1.0
    k = min(a, b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a, b = load(sys.argv[1]), load(sys.argv[2])
    keys = sorted(set(a) & set(b))
    if not keys:
        sys.exit("no episode in common")
    for name, rows in (("A", a), ("B", b)):
        sr = sum(rows[k]["success"] for k in keys) / len(keys)
        tr = sum(rows[k]["tr"] for k in keys) / len(keys)
        ends = Counter(rows[k]["end"] for k in keys)
        print(f"{name}: SR {100 * sr:.0f} %  TR {tr:.3f}  ends {dict(ends)}  ({len(keys)} episodes)")
    only_a = sum(a[k]["success"] and not b[k]["success"] for k in keys)
    only_b = sum(b[k]["success"] and not a[k]["success"] for k in keys)
    print(f"only A / only B succeeded: {only_a} / {only_b}  (sign test p = {sign_p(only_a, only_b):.3f})")
    d = [a[k]["tr"] - b[k]["tr"] for k in keys]
    n = len(d)
    mean = sum(d) / n
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1)) if n > 1 else 0.0
    se = sd / math.sqrt(n)
    better = sum(x > 0 for x in d)
    worse = sum(x < 0 for x in d)
    t = mean / se if se > 0 else float("nan")
    print(f"TR A - B: {mean:+.3f} ± {se:.3f} (t {t:.1f}; A higher in {better}, lower in {worse})")


if __name__ == "__main__":
    main()
