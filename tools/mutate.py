"""Mutation testing of the formula modules with mutmut 3 (`make mutate [MODULE=ekf]`).

mutmut derives module names from file paths and imports the mutated copy from its
``mutants/`` folder; loctool's code folders install under other names (``pipeline/`` is
``loctool.pipeline``, setuptools package-dir). So each module is mutated in a staging
folder, ``build/mutate/MODULE/``, laid out as the installed package (``loctool/pipeline/``,
``loctool/formats/``, ...), with the tests and samples beside it: there the names mutmut
records (``loctool.pipeline.ekf.x_run_ekf``) are the ones the tests import, and the
mutated ``mutants/loctool`` comes first on sys.path (ahead of the editable install's finder).
Each module runs against its own fast tests (``-m "not slow"``). Log, error and help
strings are left alone (``do_not_mutate_patterns``); the results go to
``build/mutate/MODULE/result.json`` (counts, survivors), ``survivors.txt`` (each survivor's
diff) and, for all modules run so far, ``build/mutate/summary.md``. Mutants judged
equivalent (no caller can tell them from the code) are listed with their reason in
``tools/mutants_equivalent.yaml`` and counted apart. Hypothesis does not shrink a failing
example under mutation (the ``mutate`` profile of tests/conftest.py): one kills the mutant.

``--survivors`` runs a module's last run again for its live mutants only (survivors and
equivalents), against the tests as they are now: tests written for the survivors are judged
without mutating the whole module again (the code must be what was staged; the mutants
killed before stay killed, since tests are only added). result.json keeps both wall times.

    python tools/mutate.py [MODULE ...] [--max-children N] [--survivors]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BUILD = REPO / "build" / "mutate"
#: mutants that change nothing observable, each with its one-line reason (mutant: reason)
EQUIVALENT = REPO / "tools" / "mutants_equivalent.yaml"
MUTMUT = str(Path(sys.executable).with_name("mutmut"))

#: module of loctool.pipeline → the tests that exercise it (its own fast tests)
MODULES: dict[str, list[str]] = {
    "odometry": ["tests/pipeline/test_odometry.py"],
    "calibration": ["tests/pipeline/test_calibration.py"],
    "lines": ["tests/pipeline/test_lines.py"],
    "linemap": ["tests/pipeline/test_linemap.py", "tests/pipeline/test_lines.py"],
    "ekf": ["tests/pipeline/test_ekf.py"],
    "beacons": ["tests/pipeline/test_beacons.py", "tests/pipeline/test_triangulation.py",
                "tests/pipeline/test_ekf.py"],
    "triangulation": ["tests/pipeline/test_triangulation.py"],
    "markov": ["tests/pipeline/test_multihyp.py", "tests/pipeline/test_markov.py"],
    "mcl": ["tests/pipeline/test_multihyp.py", "tests/pipeline/test_mcl.py"],
    "mapfit": ["tests/pipeline/test_mapfit.py"],
    "topological": ["tests/pipeline/test_topological.py"],
    "posegraph": ["tests/pipeline/test_posegraph.py"],
    "evaluate": ["tests/pipeline/test_evaluate.py"],
    "metrics": ["tests/pipeline/test_metrics.py"],
    "geometry": ["tests/pipeline/test_geometry.py"],
}

#: lines whose statements carry messages, not formulas: their strings are not mutated
#: (a pattern on a compound statement's first line would exclude its whole body)
QUIET = [r"\blog\.(debug|info|warning|error)\(", r"raise \w*(Error|Exception)\(",
         r"\bwarnings\.append\(", r"\bnotes\.append\(", r"\.append\(f\"", r"^\s*line \+?= f?\"",
         r"^\s*f?\"[^\"]*\"?\)?,?$"]     # a message's continuation line


def stage(module: str) -> Path:
    """build/mutate/MODULE: the package laid out as installed, tests, samples, config."""
    root = BUILD / module
    shutil.rmtree(root, ignore_errors=True)
    (root / "loctool").mkdir(parents=True)
    for d in ("cli", "pipeline", "formats", "configs"):
        shutil.copytree(REPO / d, root / "loctool" / d,
                        ignore=shutil.ignore_patterns("__pycache__"))
    _copy_tests(root / "tests")
    for d in ("samples", "configs"):      # as the tests find them from the repository root
        (root / d).symlink_to(REPO / d)
    _configure(root, module)
    return root


def _copy_tests(dst: Path) -> None:
    """The repository's tests (without the golden files) as the staged tests, replacing any."""
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(REPO / "tests", dst, ignore=shutil.ignore_patterns("__pycache__", "golden"))


def _configure(root: Path, module: str) -> None:
    """mutmut's settings in the staging folder: the module, its tests, what not to mutate."""
    tests = MODULES[module]
    toml = "\n".join([
        "[tool.mutmut]",
        f'source_paths = ["loctool/pipeline/{module}.py"]',
        'also_copy = ["loctool", "samples", "configs"]',
        "pytest_add_cli_args = [\"-p\", \"no:cacheprovider\", \"-p\", \"no:dash\", \"-q\"]",
        "pytest_add_cli_args_test_selection = " + json.dumps([*tests, "-m", "not slow"]),
        "do_not_mutate_patterns = " + json.dumps(QUIET),
        'disable_mutation_types = ["string.lower", "string.upper"]',
        "",
        "[tool.pytest.ini_options]",
        'markers = ["data: shared data", "slow: slow"]',
        "",
    ])
    (root / "pyproject.toml").write_text(toml)


def _env() -> dict[str, str]:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "LOCTOOL_MUTATE": "1"}
    if env.get("LOCTOOL_DATA"):       # the tests run in the staging folder, not the repository
        env["LOCTOOL_DATA"] = str((REPO / env["LOCTOOL_DATA"]).resolve())
    return env


def run(module: str, children: int) -> dict:
    """mutmut run in the module's staging folder; its counts and survivors."""
    root, env = stage(module), _env()
    t = time.perf_counter()
    subprocess.run([MUTMUT, "run", "--max-children", str(children)], cwd=root, env=env,
                   check=False)
    return _collect(module, root, env, children, {"wall_time_s": time.perf_counter() - t})


def rerun_survivors(module: str, children: int) -> dict:
    """The last run's live mutants of MODULE (survivors and equivalents) tested again with
    the tests as they are now, copied into the staging folder and mutmut's copy of it."""
    root = BUILD / module
    if not (root / "result.json").is_file():
        raise SystemExit(f"mutate: {module} has no run to take up; run it first")
    src = f"pipeline/{module}.py"
    if (REPO / src).read_bytes() != (root / "loctool" / src).read_bytes():
        raise SystemExit(f"mutate: {src} changed since {module} was staged; run it again whole")
    last = json.loads((root / "result.json").read_text())
    _configure(root, module)             # the module's tests as MODULES lists them now
    for dst in (root / "tests", root / "mutants" / "tests"):
        _copy_tests(dst)
    env = _env()
    alive = [*last["survived"], *last["equivalent"]]
    t = time.perf_counter()
    subprocess.run([MUTMUT, "run", "--max-children", str(children), *alive], cwd=root,
                   env=env, check=False)
    return _collect(module, root, env, children,
                    {"wall_time_s": last["wall_time_s"],
                     "survivors_rerun_s": last.get("survivors_rerun_s", 0.0)
                     + time.perf_counter() - t}, set(alive))


def _collect(module: str, root: Path, env: dict[str, str], children: int,
             times: dict[str, float], rerun: set[str] | None = None) -> dict:
    """result.json and survivors.txt of the module's mutmut results as they stand; after
    ``rerun`` (the live mutants of the last run), every other mutant is one that run killed
    (mutmut marks them "not checked" once the tests changed)."""
    out = subprocess.run([MUTMUT, "results", "--all", "true"], cwd=root, env=env,
                         capture_output=True, text=True, check=False).stdout
    status = dict(line.strip().rpartition(": ")[::2] for line in out.splitlines()
                  if ": " in line)
    if rerun is not None:
        status = {n: s if n in rerun else "killed" for n, s in status.items()}
    counts = Counter(status.values())
    killed = counts["killed"] + counts["timeout"]
    total = sum(counts.values())
    res: dict = {"module": module, "mutants": total, "killed": killed,
                 "counts": dict(counts), "score": killed / total if total else None,
                 **{k: round(v, 1) for k, v in times.items()},
                 **_split(n for n, s in status.items() if s in ("survived", "no tests"))}
    survived: list[str] = res["survived"]
    (root / "result.json").write_text(json.dumps(res, indent=1) + "\n")

    # each survivor's diff, to write the test that kills it (or to judge it equivalent);
    # one mutmut process each, so as many at once as mutmut had workers. Functions no
    # test calls are listed by name instead (a diff per mutant there says nothing more)
    untested = {n for n, s in status.items() if s == "no tests"}
    by_function = Counter(n.rsplit("__mutmut_", 1)[0] for n in untested)

    def show(name: str) -> str:
        return subprocess.run([MUTMUT, "show", name], cwd=root, env=env, capture_output=True,
                              text=True, check=False).stdout

    with ThreadPoolExecutor(children) as pool:
        diffs = list(pool.map(show, [n for n in survived if n not in untested]))
    head = [f"# no test calls {f}: {k} mutants" for f, k in sorted(by_function.items())]
    (root / "survivors.txt").write_text("\n".join(head + diffs))
    return res


def _equivalent() -> dict[str, str]:
    if not EQUIVALENT.is_file():
        return {}
    import yaml

    return dict(yaml.safe_load(EQUIVALENT.read_text()) or {})


def _split(alive: Iterable[str]) -> dict[str, list[str]]:
    """The mutants no test killed, as those listed equivalent and the survivors."""
    equivalent = _equivalent()
    names = sorted(alive)
    return {"equivalent": [n for n in names if n in equivalent],
            "survived": [n for n in names if n not in equivalent]}


def _done() -> list[dict]:
    """The results of every module run so far, survivors sorted again into equivalent
    and not by the list as it is now."""
    out = []
    for p in sorted(BUILD.glob("*/result.json")):
        r = json.loads(p.read_text())
        out.append({**r, **_split(r["equivalent"] + r["survived"])})
    return out


def summary(results: list[dict]) -> str:
    """The table the README reports: survivors are the mutants no test killed (untested
    code included), less those listed as equivalent."""
    rows = ["| module | mutants | killed | equivalent | survived | killed % | wall time "
            "(+ survivors again) |",
            "|---|---|---|---|---|---|---|"]
    for r in results:
        rows.append(f"| {r['module']} | {r['mutants']} | {r['killed']} | "
                    f"{len(r['equivalent'])} | {len(r['survived'])} | "
                    f"{100 * (r['score'] or 0):.1f}% | {r['wall_time_s']:.0f} s"
                    + (f" + {r['survivors_rerun_s']:.0f} s" if "survivors_rerun_s" in r else "")
                    + " |")
    return "\n".join(rows) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", help=f"of {', '.join(MODULES)} (default: all)")
    ap.add_argument("--max-children", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--summary", action="store_true",
                    help="only print the table of the modules run so far (equivalents as "
                         "tools/mutants_equivalent.yaml lists them now)")
    ap.add_argument("--survivors", action="store_true",
                    help="test only the last run's live mutants again, with the tests as "
                         "they are now")
    a = ap.parse_args()
    if a.summary:
        print(summary(_done()))
        return 0
    unknown = [m for m in a.modules if m not in MODULES]
    if unknown:
        print(f"mutate: unknown module(s) {unknown}; choose from {', '.join(MODULES)}")
        return 2
    results = []
    for m in a.modules or list(MODULES):
        results.append((rerun_survivors if a.survivors else run)(m, a.max_children))
        print(f"mutate: {m}: {results[-1]['killed']}/{results[-1]['mutants']} killed",
              file=sys.stderr)
    (BUILD / "summary.md").write_text(summary(_done()))
    print(summary(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
