"""Sign-flip mutation testing of ``sim.dynamics.rigid_body_derivative``.

How it works. Every ``+`` and ``-`` operator token (binary and unary) inside
``rigid_body_derivative`` is a mutant: the token is flipped (``+`` <-> ``-``),
the mutated ``sim/dynamics.py`` is written into a copy of the ``sim`` package
in a temporary directory, together with copies of the dynamics tests, and
pytest runs those tests there (``-x -q``). The temporary directory is pytest's
rootdir and comes first on ``PYTHONPATH``; a conftest there refuses to run
unless ``sim.dynamics`` was imported from the copy, so a mutant can never be
reported as caught by accident. The real ``sim/dynamics.py`` is only read.

A mutant is *caught* when the tests fail, *survived* when they pass. The
unmutated copy must pass first (otherwise nothing can be concluded). Exit
status: 0 when every mutant is caught, 1 when any survived, 2 on a setup error.

    python3 tools/mutate_dynamics.py [-j JOBS] [--python PYTHON]
"""

from __future__ import annotations

import argparse
import ast
import io
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tokenize
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "sim" / "dynamics.py"
FUNCTION = "rigid_body_derivative"
TESTS = ("tests/test_dynamics_invariants.py", "tests/test_dynamics.py")
GUARD_EXIT = 3  # pytest.exit return code of the conftest guard

# The guard, and no shrinking of hypothesis counterexamples: a mutant needs one failing example,
# not the minimal one (shrinking took 30-45 s per translational mutant).
CONFTEST = '''\
import pathlib
import pytest
import sim.dynamics
from hypothesis import Phase, settings

settings.register_profile("mutation", phases=[Phase.explicit, Phase.generate])
settings.load_profile("mutation")

_here = pathlib.Path(__file__).resolve().parent
if pathlib.Path(sim.dynamics.__file__).resolve().parent.parent != _here:
    pytest.exit(f"sim.dynamics imported from {sim.dynamics.__file__}, not the mutated copy", returncode=%d)
''' % GUARD_EXIT

# A '+'/'-' is unary when what precedes it cannot end an operand.
_OPERAND_END_OPS = {")", "]", "}"}
_UNARY_AFTER_KEYWORDS = {"return", "and", "or", "not", "in", "is", "if", "else", "lambda", "yield"}


@dataclass(frozen=True)
class Mutant:
    line: int
    col: int
    op: str  # the original token, "+" or "-"
    unary: bool

    @property
    def label(self) -> str:
        kind = "unary" if self.unary else "binary"
        return f"{kind} {self.op} -> {'-' if self.op == '+' else '+'}"


def function_lines(source: str, name: str) -> tuple[int, int]:
    """First and last line of the body of the top-level function ``name`` (docstring excluded)."""
    for node in ast.parse(source).body:
        if isinstance(node, ast.FunctionDef) and node.name == name:
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                body = body[1:]
            return body[0].lineno, node.end_lineno
    raise SystemExit(f"{name} not found in {SOURCE}")


def find_mutants(source: str) -> list[Mutant]:
    """Every '+'/'-' operator token inside the function body, in source order."""
    first, last = function_lines(source, FUNCTION)
    out: list[Mutant] = []
    prev: tokenize.TokenInfo | None = None
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type in (tokenize.NL, tokenize.NEWLINE, tokenize.COMMENT, tokenize.INDENT, tokenize.DEDENT):
            continue
        if tok.type == tokenize.OP and tok.string in "+-" and first <= tok.start[0] <= last:
            unary = prev is None or (prev.type == tokenize.OP and prev.string not in _OPERAND_END_OPS) or (
                prev.type == tokenize.NAME and prev.string in _UNARY_AFTER_KEYWORDS)
            out.append(Mutant(tok.start[0], tok.start[1], tok.string, unary))
        prev = tok
    return out


def mutate(source: str, m: Mutant) -> str:
    lines = source.splitlines(keepends=True)
    line = lines[m.line - 1]
    assert line[m.col] == m.op, (m, line)
    lines[m.line - 1] = line[:m.col] + ("-" if m.op == "+" else "+") + line[m.col + 1:]
    return "".join(lines)


def make_tree(workdir: Path, dynamics_source: str) -> Path:
    """A self-contained copy: sim/ (with the given dynamics.py), the dynamics tests, the guard."""
    shutil.copytree(ROOT / "sim", workdir / "sim", ignore=shutil.ignore_patterns("__pycache__"))
    (workdir / "sim" / "dynamics.py").write_text(dynamics_source)
    (workdir / "tests").mkdir()
    for t in TESTS:
        shutil.copy2(ROOT / t, workdir / t)
    (workdir / "conftest.py").write_text(CONFTEST)
    (workdir / "pytest.ini").write_text("[pytest]\naddopts = -p no:cacheprovider\n")
    return workdir


def run_tests(workdir: Path, python: str) -> tuple[int, str, float]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(workdir), os.environ.get("PYTHONPATH", "")]).rstrip(
        os.pathsep), PYTHONDONTWRITEBYTECODE="1", QUADLINK_NO_JIT="1")
    t0 = time.perf_counter()
    p = subprocess.run([python, "-m", "pytest", "-x", "-q", "--rootdir", str(workdir), *TESTS], cwd=workdir,
                       env=env, capture_output=True, text=True, timeout=600)
    return p.returncode, p.stdout + p.stderr, time.perf_counter() - t0


def first_failure(output: str) -> str:
    for line in output.splitlines():
        if line.startswith("FAILED"):
            return line.split(" - ")[0].removeprefix("FAILED ").split("::", 1)[-1]
    return ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-j", "--jobs", type=int, default=2, help="mutants tested in parallel (default 2)")
    ap.add_argument("--python", default=sys.executable, help="interpreter that runs pytest")
    args = ap.parse_args(argv)

    source = SOURCE.read_text()
    mutants = find_mutants(source)
    with tempfile.TemporaryDirectory(prefix="mutate_dynamics_") as tmp:
        tmp_path = Path(tmp)
        rc, out, dt = run_tests(make_tree(tmp_path / "baseline", source), args.python)
        if rc != 0:
            print(out)
            print(f"baseline (unmutated) tests fail (exit {rc}): nothing to conclude", file=sys.stderr)
            return 2
        print(f"baseline: unmutated copy passes ({dt:.1f} s); {len(mutants)} mutants in {FUNCTION}")

        def one(k_m: tuple[int, Mutant]) -> tuple[Mutant, int, str, float]:
            k, m = k_m
            rc, out, dt = run_tests(make_tree(tmp_path / f"m{k:03d}", mutate(source, m)), args.python)
            return m, rc, out, dt

        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            results = list(pool.map(one, enumerate(mutants)))

    lines = source.splitlines()
    survived = errors = 0
    print(f"{'mutation':<18} {'line':>4}  {'result':<8} {'s':>5}  code / first failing test")
    for m, rc, out, dt in results:
        if rc == GUARD_EXIT or rc not in (0, 1):
            status, errors = "ERROR", errors + 1  # collection error, guard, timeout: not a verdict
        elif rc == 0:
            status, survived = "SURVIVED", survived + 1
        else:
            status = "caught"
        code = lines[m.line - 1].strip()
        print(f"{m.label:<18} {m.line:>4}  {status:<8} {dt:5.1f}  {code}")
        if status != "SURVIVED":
            print(f"{'':<38}-> {first_failure(out) or out.strip().splitlines()[-1]}")
    caught = len(results) - survived - errors
    print(f"\n{caught}/{len(results)} caught, {survived} survived, {errors} errors")
    if errors:
        return 2
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
