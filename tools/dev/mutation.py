"""Run mutmut (3.x) over rhcast source files: ``python tools/dev/mutation.py run comms/exact.py``.

mutmut names every mutant after its file's path (``comms/exact.py`` -> ``comms.exact``) and
activates a mutant only inside the module of that name, but the tests import the file as
``rhcast.comms.exact`` (setuptools ``package-dir`` maps the top-level folders into the
``rhcast`` namespace). So this script stages a copy of the repository laid out as the
installed package (``rhcast/comms/exact.py``, ...) plus ``tests/`` under
``build/mutation/<package>/`` and runs mutmut there, with mutmut's own ``mutants/`` copy
first on ``sys.path``. The shared mutmut settings live in ``pyproject.toml``
``[tool.mutmut]``; this script adds the ones that depend on what is mutated
(``source_paths``, ``also_copy``, the test selection). See ``docs/testing.md``.

Subcommands:

- ``run TARGET... [--tests PATH...] [--max-children N] [--survivors]``: TARGET is a file
  (``comms/exact.py``) or a package folder (``comms``); all targets must lie in one package.
  Only the mutants of the named files are run (all of them, again, each time; results of
  other files are kept); ``--survivors`` re-runs only the ones that survived (or had no test)
  so far, with the ``--tests`` given now (a survivor that survives the new selection too
  survives their union); ``--not-run`` only the ones never run (to resume a stopped run);
  ``--mutants GLOB...`` narrows any of these to mutant names matching a glob.
- ``summary PACKAGE``: per file, the number of mutants, killed, survived and untested.
- ``results PACKAGE [--all]``: mutmut's list of surviving (``--all``: every) mutant.
- ``survivors PACKAGE``: every surviving mutant as ``file:line``, name, the original and the
  mutated line (tab-separated; the line is the first changed one in the repository's file).
- ``show PACKAGE MUTANT``: the diff of one mutant.

mutmut is a developer tool and not a dependency: ``.venv/bin/pip install 'mutmut>=3.3'``.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import filecmp
import fnmatch
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
STAGE_ROOT = REPO / "build" / "mutation"
ROOT_PACKAGE = "rhcast"


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


def _folders() -> dict[str, str]:
    """Subpackage name (``comms``) -> repository folder (``comms``), from ``package-dir``."""
    mapping = _pyproject()["tool"]["setuptools"]["package-dir"]
    out = {}
    for package, folder in mapping.items():
        head, _, sub = package.partition(".")
        if head == ROOT_PACKAGE and sub and "." not in sub:
            out[sub] = folder
    return out


def _sync_tree(src: Path, dst: Path) -> None:
    """Make ``dst`` a copy of ``src``; unchanged files keep their mtime (mutmut's cache key)."""
    wanted = set()
    for path in src.rglob("*"):
        rel = path.relative_to(src)
        if any(part in {"__pycache__", ".hypothesis", ".pytest_cache"} for part in rel.parts):
            continue
        if rel.parts and rel.parts[0] == "dev" and src.name == "tools":
            continue  # this script's folder is not part of the package
        wanted.add(rel)
        target = dst / rel
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        elif not target.exists() or not filecmp.cmp(path, target, shallow=False):
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
    if dst.exists():
        for path in sorted(dst.rglob("*"), reverse=True):
            rel = path.relative_to(dst)
            if rel not in wanted and not any(p in {"__pycache__"} for p in rel.parts):
                shutil.rmtree(path) if path.is_dir() else path.unlink()


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _toml_table(name: str, table: dict) -> str:
    return f"[{name}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in table.items())


def _resolve(targets: list[str]) -> tuple[str, list[str]]:
    """The one subpackage the targets lie in and mutmut's name patterns for them."""
    by_folder = {folder: sub for sub, folder in _folders().items()}
    packages, patterns = set(), []
    for target in targets:
        rel = Path(target)
        if rel.is_absolute():
            rel = rel.resolve().relative_to(REPO)
        folder, *rest = rel.parts
        if folder not in by_folder or not (REPO / rel).exists():
            sys.exit(f"TARGET must be a file or folder of one of {sorted(by_folder)}; got {target!r}")
        sub = by_folder[folder]
        packages.add(sub)
        if rest:
            dotted = ".".join([ROOT_PACKAGE, sub, *rest]).removesuffix(".py")
            patterns.append(f"{dotted}.*")
    if len(packages) != 1:
        sys.exit(f"all targets must lie in one package; got {sorted(packages)}")
    (sub,) = packages
    return sub, patterns


def _stage(sub: str, tests: list[str]) -> Path:
    folders = _folders()
    stage = STAGE_ROOT / sub
    pkg = stage / ROOT_PACKAGE
    pkg.mkdir(parents=True, exist_ok=True)
    for path in (REPO / ROOT_PACKAGE).glob("*.py"):
        if not (pkg / path.name).exists() or not filecmp.cmp(path, pkg / path.name, shallow=False):
            shutil.copy2(path, pkg / path.name)
    for name, folder in folders.items():
        _sync_tree(REPO / folder, pkg / name)
    _sync_tree(REPO / "tests", stage / "tests")
    # mutmut copies tests/ into mutants/ without deleting: drop the old copy so a renamed or
    # deleted test cannot keep killing mutants.
    shutil.rmtree(stage / "mutants" / "tests", ignore_errors=True)

    data = _pyproject()["tool"]
    settings = dict(data.get("mutmut", {}))
    settings["source_paths"] = [f"{ROOT_PACKAGE}/{sub}"]
    settings["also_copy"] = [f"{ROOT_PACKAGE}/{p.name}" for p in sorted((REPO / ROOT_PACKAGE).glob("*.py"))] + [
        f"{ROOT_PACKAGE}/{name}" for name in folders if name != sub
    ]
    settings["pytest_add_cli_args_test_selection"] = tests or [f"tests/{sub}"]
    text = "# generated by tools/dev/mutation.py from the repository's pyproject.toml\n"
    text += _toml_table("tool.pytest.ini_options", data["pytest"]["ini_options"]) + "\n"
    text += _toml_table("tool.mutmut", settings)
    (stage / "pyproject.toml").write_text(text, encoding="utf-8")
    return stage


def _mutmut() -> str:
    exe = Path(sys.executable).parent / "mutmut"
    found = str(exe) if exe.exists() else shutil.which("mutmut")
    if not found:
        sys.exit("mutmut is not installed: .venv/bin/pip install 'mutmut>=3.3'")
    return found


def _function_of(mutant: str) -> str:
    """``rhcast.comms.exact.xǁReachableChainǁbuild__mutmut_16`` -> ``xǁReachableChainǁbuild``."""
    return mutant.rsplit("__mutmut_", 1)[0].rsplit(".", 1)[1]


def _metas(stage: Path):
    """``(repository path, meta)`` of every mutated file: mutmut's exit codes and function hashes."""
    for meta in sorted((stage / "mutants" / ROOT_PACKAGE).rglob("*.py.meta")):
        for attempt in range(20):
            try:
                data = json.loads(meta.read_text(encoding="utf-8"))
                break
            except json.JSONDecodeError:  # mutmut is rewriting it (a run in progress)
                time.sleep(0.1)
        else:
            raise RuntimeError(f"cannot read {meta}")
        if data["exit_code_by_key"]:
            rel = meta.relative_to(stage / "mutants" / ROOT_PACKAGE).with_suffix("")
            sub, *rest = rel.parts
            yield str(Path(_folders()[sub], *rest)), data


def _record(stage: Path, tests: list[str] | None = None) -> None:
    """Copy mutmut's verdicts into ``ledger.json``, keyed by mutant, with the function's hash.

    mutmut forgets every verdict when its test selection changes (a different ``--tests``),
    so the verdicts are kept here: a verdict counts while its function's source is unchanged.
    """
    path = stage / "ledger.json"
    ledger = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
    for _, data in _metas(stage):
        hashes = data["hash_by_function_name"]
        for name, code in data["exit_code_by_key"].items():
            if code is not None:
                entry = {"code": code, "hash": hashes.get(_function_of(name))}
                old = ledger.get(name)
                same = bool(old) and old.get("hash") == entry["hash"]
                if same and (old.get("code") == code or (code in (5, 33) and old.get("code") == 0)):
                    continue  # unchanged, or a narrower selection without its tests: still survived
                entry["tests"] = tests if tests is not None else (old or {}).get("tests")
                ledger[name] = entry
    path.write_text(json.dumps(ledger, indent=0, sort_keys=True, ensure_ascii=False), encoding="utf-8")


def _results(stage: Path) -> dict[str, dict[str, int | None]]:
    """Per mutated file (repository path), the exit code of every mutant (0 = survived, None = not run).

    From the ledger where the function is unchanged since the verdict, else from mutmut.
    """
    path = stage / "ledger.json"
    ledger = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
    out = {}
    for rel, data in _metas(stage):
        hashes = data["hash_by_function_name"]
        codes = {}
        for name, code in data["exit_code_by_key"].items():
            entry = ledger.get(name)
            if code is None and entry and entry["hash"] == hashes.get(_function_of(name)):
                code = entry["code"]
            codes[name] = code
        out[rel] = codes
    return out


def _function_sources(path: Path, *, raw: bool = False) -> dict[str, tuple[int, list[str]]]:
    """Every function of a file as ``name -> (first line, source lines)``.

    Named as mutmut names them (``x_name``, methods ``xǁClassǁname``), or as written (``raw``:
    mutmut's copy already holds them under those names).
    """
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    out = {}
    tree = ast.parse(text)
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    key = item.name if raw else f"xǁ{node.name}ǁ{item.name}"
                    out[key] = (item.lineno, lines[item.lineno - 1 : item.end_lineno])
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            out[node.name if raw else f"x_{node.name}"] = (node.lineno, lines[node.lineno - 1 : node.end_lineno])
    return out


def _survivor_lines(stage: Path, codes_wanted=(0,)) -> list[str]:
    """``file:line  old -> new`` for every mutant with one of ``codes_wanted``, from mutmut's copy."""
    rows = []
    for rel, codes in _results(stage).items():
        names = [n for n, c in codes.items() if c in codes_wanted]
        if not names:
            continue
        sub, *rest = Path(rel).parts
        pkg_rel = Path(ROOT_PACKAGE, {f: s for s, f in _folders().items()}[sub], *rest)
        mutated = _function_sources(stage / "mutants" / pkg_rel, raw=True)
        original = _function_sources(stage / pkg_rel)
        for name in sorted(names, key=lambda n: (n.rsplit("__mutmut_", 1)[0], int(n.rsplit("_", 1)[1]))):
            func = _function_of(name)
            short = name.rsplit(".", 1)[1]
            start, orig = original[func]
            _, orig_m = mutated[f"{func}__mutmut_orig"] if f"{func}__mutmut_orig" in mutated else (0, [])
            _, mut = mutated[short] if short in mutated else (0, [])
            diff = [d for d in difflib.ndiff(orig_m[1:], mut[1:]) if d[:2] in ("- ", "+ ")]
            old = [d[2:].strip() for d in diff if d.startswith("- ")]
            new = [d[2:].strip() for d in diff if d.startswith("+ ")]
            offset = next((k for k, line in enumerate(orig_m[1:]) if old and line.strip() == old[0]), None)
            line = start + 1 + offset if offset is not None else start
            rows.append(f"{rel}:{line}\t{short}\t{' / '.join(old)}\t{' / '.join(new)}")
    return rows


def _summary(stage: Path) -> str:
    # exit codes as mutmut reads them (mutmut.stats.status_by_exit_code); a timeout is a
    # mutant whose tests ran over their CPU limit (a runaway loop): caught, counted apart
    killed, timeout = {1, 3, 37}, {24, -24, 36, 152, 255}
    lines = [f"{'file':34} {'mutants':>8} {'killed':>7} {'timeout':>8} {'survived':>9} {'no tests':>9} {'not run':>8}"]
    for path, codes in _results(stage).items():
        v = list(codes.values())
        lines.append(f"{path:34} {len(v):8d} {sum(c in killed for c in v):7d} {sum(c in timeout for c in v):8d} "
                     f"{v.count(0):9d} {sum(c in (5, 33) for c in v):9d} {v.count(None):8d}")
    return "\n".join(lines)


def _call(stage: Path, args: list[str]) -> int:
    env = dict(os.environ)
    # one core per worker: BLAS threads would oversubscribe a shared machine
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    env.pop("PYTHONPATH", None)
    return subprocess.call([_mutmut(), *args], cwd=stage, env=env)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns mutmut's exit code."""
    parser = argparse.ArgumentParser(prog="tools/dev/mutation.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="mutate files of one package and run their tests")
    run.add_argument("targets", nargs="+", metavar="TARGET")
    run.add_argument("--tests", nargs="+", default=[], metavar="PATH", help="test files (default tests/<package>)")
    run.add_argument("--max-children", type=int, default=1, help="parallel mutmut workers (default 1)")
    run.add_argument("--survivors", action="store_true",
                     help="re-run only the mutants that survived (or had no tests) with the given --tests")
    run.add_argument("--not-run", action="store_true", help="run only the mutants not run yet (resume a stopped run)")
    run.add_argument("--mutants", nargs="+", default=[], metavar="GLOB",
                     help="only mutants whose name matches a glob (e.g. '*ǁ_finish__mutmut_*')")
    summ = sub.add_parser("summary", help="count mutants per file")
    summ.add_argument("package")
    res = sub.add_parser("results", help="list surviving mutants")
    res.add_argument("package")
    res.add_argument("--all", action="store_true", help="list killed mutants too")
    surv = sub.add_parser("survivors", help="surviving mutants as file:line, name, old line, new line (TSV)")
    surv.add_argument("package")
    show = sub.add_parser("show", help="show one mutant's diff")
    show.add_argument("package")
    show.add_argument("mutant")
    args = parser.parse_args(argv)

    if args.command == "run":
        package, patterns = _resolve(args.targets)
        if (STAGE_ROOT / package / "mutants").exists():
            _record(STAGE_ROOT / package)  # before mutmut resets them for a new test selection
        stage = _stage(package, args.tests)
        if args.survivors or args.not_run:
            wanted = {None} if args.not_run else set()
            if args.survivors:
                wanted |= {0, 5, 33}  # survived, or no test called the function
            prefixes = tuple(p.removesuffix("*") for p in patterns) or ("",)
            patterns = [name for codes in _results(stage).values() for name, code in codes.items()
                        if code in wanted and name.startswith(prefixes)]
            if not patterns:
                print("no surviving mutants to re-run")
                return 0
        if args.mutants:
            if args.survivors or args.not_run:
                patterns = [p for p in patterns if any(fnmatch.fnmatch(p, m) for m in args.mutants)]
            else:
                patterns = list(args.mutants)  # mutmut matches the globs itself
            if not patterns:
                print("no mutants match --mutants")
                return 0
        code = _call(stage, ["run", "--max-children", str(args.max_children), *patterns])
        _record(stage, args.tests or [f"tests/{package}"])
        return code
    stage = STAGE_ROOT / _resolve([args.package])[0]
    if not (stage / "mutants").exists():
        sys.exit(f"no mutmut run for {args.package!r} yet: run `tools/dev/mutation.py run {args.package}` first")
    if args.command == "summary":
        print(_summary(stage))
        return 0
    if args.command == "survivors":
        print("\n".join(_survivor_lines(stage)))
        return 0
    if args.command == "results":
        return _call(stage, ["results", *(["--all", "true"] if args.all else [])])
    return _call(stage, ["show", args.mutant])


if __name__ == "__main__":
    raise SystemExit(main())
