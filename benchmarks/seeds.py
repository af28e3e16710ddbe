"""Seed spread of a training config: k runs (seeds 0..k-1) per variant, mean and spread of
each test source's medians, so that a change is called better only outside the spread.

    python benchmarks/seeds.py --config configs/real_cpu.py --seeds 3 --workdir runs/seeds \
        [--variant "no-rotaug:data.rotation_augment.roll_deg=0"] [--override KEY=VALUE ...]

Each run is `train.py --config CONFIG --config.seed=s [overrides] --workdir
WORKDIR/<variant>/seed<s>`; a finished run (its summary.json written) is read, not
rerun, so the script resumes where it stopped. A variant is `name:KEY=VALUE,KEY=VALUE`
("base" with no overrides is always run first); the key `config` gives the variant its
own config (`name:config=configs/x.py:arg`), for levers that are not one value. Rows:
every row of the test tables, plus the validation criterion of each stage's selected
model when the config has validation sources. Prints one table and writes JSON (`--json`).
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent


def parse_variant(text):
    """`name:KEY=VALUE,KEY=VALUE` (or `name`) -> `(name, config or None,
    ["--config.KEY=VALUE", ...])`; the key `config` is the variant's config path."""
    name, _, rest = text.partition(":")
    config, overrides = None, []
    for kv in (kv.strip() for kv in rest.split(",") if kv.strip()):
        key, eq, value = kv.partition("=")
        if not eq:
            raise ValueError(f"variant {name!r}: override {kv!r} is not KEY=VALUE")
        if key == "config":
            config = value
        else:
            overrides.append(f"--config.{kv}")
    return name, config, overrides


def run_seed(config, workdir, seed, overrides, log):
    """Trains one seed (unless its summary exists); returns `(summary, selection)`."""
    summary = workdir / "summary.json"
    if not summary.is_file():
        cmd = [sys.executable, str(ROOT / "train.py"), "--config", str(config),
               f"--config.seed={seed}", *overrides, "--workdir", str(workdir)]
        print(" ".join(cmd), flush=True)
        workdir.mkdir(parents=True, exist_ok=True)
        with open(workdir / "train.log", "a") as out:
            result = subprocess.run(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} exited {result.returncode}; see "
                               f"{workdir / 'train.log'}")
    selection = {}
    for path in sorted((workdir / "selection").glob("*/history.json")):
        history = json.loads(path.read_text())["history"]
        selection[path.parent.name] = min(history, key=lambda h: h[1])
    log(f"{workdir}: done")
    return json.loads(summary.read_text()), selection


def spread(values):
    """dict(mean, std (ddof 1; 0 for one value), min, max, values) of finite floats."""
    v = np.asarray(values, np.float64)
    return dict(mean=float(v.mean()), std=float(v.std(ddof=1)) if v.size > 1 else 0.0,
                min=float(v.min()), max=float(v.max()), values=[float(x) for x in v])


def collect(runs):
    """`{(source, row): [median per seed]}` from `[(summary, selection)]` of one variant."""
    medians = {}
    for summary, selection in runs:
        for source, rows in summary.items():
            for row, s in rows.items():
                medians.setdefault((source, row), []).append(s["median"])
        for stage, (_, value, _) in selection.items():
            medians.setdefault(("validation", f"{stage} (selected)"), []).append(value)
    return medians


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--workdir", required=True, type=pathlib.Path)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--variant", action="append", default=[],
                        help="name:KEY=VALUE,... (repeatable); 'base' is always run")
    parser.add_argument("--override", action="append", default=[],
                        help="KEY=VALUE for every run (e.g. a shortened schedule)")
    parser.add_argument("--json", default=None, help="default: WORKDIR/seeds.json")
    args = parser.parse_args()
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    common = [f"--config.{o}" for o in args.override]
    variants = [("base", None, [])] + [parse_variant(v) for v in args.variant]
    names = [n for n, _, _ in variants]
    if len(set(names)) != len(names):
        parser.error(f"variant names must be unique: {names}")

    table = []
    for name, config, overrides in variants:
        runs = [run_seed(config or args.config, args.workdir / name / f"seed{s}", s,
                         common + overrides,
                         lambda m: print(m, file=sys.stderr, flush=True))
                for s in range(args.seeds)]
        for (source, row), values in collect(runs).items():
            table.append(dict(variant=name, source=source, row=row, **spread(values)))

    print(f"\nmedian error (deg) over seeds 0..{args.seeds - 1}, {args.config}, "
          f"cpu cores {os.cpu_count()}")
    print("| variant | source | row | mean | std | min | max |")
    print("|---|---|---|---:|---:|---:|---:|")
    for t in table:
        print(f"| {t['variant']} | {t['source']} | {t['row']} | {t['mean']:.2f} | "
              f"{t['std']:.2f} | {t['min']:.2f} | {t['max']:.2f} |")
    out = pathlib.Path(args.json or args.workdir / "seeds.json")
    out.write_text(json.dumps(dict(config=args.config, seeds=args.seeds, overrides=args.override,
                                   variants={n: dict(config=c or args.config, overrides=o)
                                             for n, c, o in variants}, rows=table), indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
