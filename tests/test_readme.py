"""README.md is the user's manual: its commands answer ``--help``, its Layout is the tree, and it
holds no run provenance (commit hashes, load figures, run dates).

Every ``python -m MODULE`` of README.md (fenced blocks and inline code) runs as
``python -m MODULE --help``: the repository's modules one after the other in one subprocess
(``runpy``, as ``python -m`` runs them; one interpreter start and one import of JAX for all),
any other module (``pytest``) in its own subprocess beside it.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_LINES = 260
# the two setup commands, as CI runs them (the second one is CI's test command)
SETUP = (
    "python3 -m venv .venv && . .venv/bin/activate && pip install -e . && python -m experiments.sweep",
    'python3 -m venv .venv && . .venv/bin/activate && pip install -e ".[test]" && python -m pytest -q',
)
PROJECT_PACKAGES = ("experiments", "benchmarks", "gatejax")

FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.M | re.S)
INLINE = re.compile(r"`([^`]+)`")
COMMAND = re.compile(r"(?<![\w.-])python -m ([A-Za-z_][\w.]*)")
# a commit hash: 7-40 hex digits with at least one letter and one digit, as a word of its own
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", re.I)
LOAD = re.compile(r"load average|loadavg|\bload (?:of )?\d", re.I)
DATE = re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b")

# runs `python -m NAME --help` for each NAME of argv in this one process; prints a JSON line
RUNNER = r"""
import contextlib, io, json, runpy, sys
names = sys.argv[1:]
results = {}
for name in names:
    buf = io.StringIO()
    sys.argv = [name, "--help"]
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            runpy.run_module(name, run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as e:
        code = 0 if e.code is None else e.code
    except BaseException as e:  # noqa: BLE001 - reported per module
        code = f"{type(e).__name__}: {e}"
    text = buf.getvalue()
    results[name] = [code, "usage:" in text.lower(), text[:800] + "\n...\n" + text[-1500:]]
sys.stdout.write("\nRESULTS " + json.dumps(results) + "\n")
"""


def readme() -> str:
    return README.read_text(encoding="utf-8")


def fenced_blocks(text: str) -> list[tuple[str, str]]:
    """``(info string, body)`` of every fenced code block, in order."""
    return [(m.group(1).strip(), m.group(2)) for m in FENCE.finditer(text)]


def commands(text: str) -> list[str]:
    """Every ``python -m ...`` command of the fenced blocks and the inline code, in order."""
    found = []
    for _, body in fenced_blocks(text):
        found += [line.strip() for line in body.splitlines() if COMMAND.search(line)]
    prose = FENCE.sub("", text)
    found += [" ".join(span.split()) for span in INLINE.findall(prose) if COMMAND.search(" ".join(span.split()))]
    return found


def modules(text: str) -> list[str]:
    """The distinct modules of README's ``python -m`` commands, in order of first appearance."""
    seen: dict[str, None] = {}
    for cmd in commands(text):
        for name in COMMAND.findall(cmd):
            seen.setdefault(name, None)
    return list(seen)


def layout_paths(text: str) -> list[tuple[Path, bool]]:
    """``(path, is a folder)`` of every entry of the Layout section's tree (paths relative to
    the repository root).

    Each line is ``<indent><name>[, <name>...]  <description>``: two spaces of indent per
    level, names separated by ", ", the description after two or more spaces; a name ending
    in ``/`` is a folder, and the parent of the lines indented under it."""
    section = text.split("\n## Layout", 1)
    assert len(section) == 2, "README.md has no '## Layout' section"
    blocks = fenced_blocks(section[1])
    assert blocks, "the Layout section has no code block"
    paths, parents = [], {}
    for line in blocks[0][1].splitlines():
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip(" "))
        assert indent % 2 == 0, f"Layout line indented by an odd number of spaces: {line!r}"
        depth = indent // 2
        assert depth == 0 or depth - 1 in parents, f"Layout line indented under no folder: {line!r}"
        head = re.split(r"\s{2,}", line.strip(), maxsplit=1)[0]
        names = [n.strip() for n in head.split(",")]
        base = parents[depth - 1] if depth else Path()
        for name in names:
            assert name and " " not in name, f"Layout line does not start with a path: {line!r}"
            paths.append((base / name, name.endswith("/")))
        for d in [d for d in parents if d >= depth]:
            del parents[d]
        if len(names) == 1 and names[0].endswith("/"):
            parents[depth] = base / names[0]
    return paths


def test_readme_is_short():
    n = len(readme().splitlines())
    assert n <= MAX_LINES, f"README.md has {n} lines (at most {MAX_LINES}); move detail to docs/"


def test_readme_starts_with_the_two_setup_commands():
    bash = [body.strip() for info, body in fenced_blocks(readme()) if info == "bash"]
    assert len(bash) >= 2, "README.md needs the two setup commands as its first ```bash blocks"
    assert tuple(bash[:2]) == SETUP, f"the first two ```bash blocks must be exactly {SETUP}, got {bash[:2]}"


def test_readme_has_no_run_provenance():
    problems = []
    for i, line in enumerate(readme().splitlines(), 1):
        for what, pattern in (("a commit hash", HASH), ("a load figure", LOAD), ("a run date", DATE)):
            m = pattern.search(line)
            if m:
                problems.append(f"line {i}: {what} {m.group(0)!r}: {line.strip()}")
    assert not problems, "README.md holds run provenance (it belongs in docs/):\n" + "\n".join(problems)


def test_layout_paths_exist():
    paths = layout_paths(readme())
    assert len(paths) > 20, f"the Layout section names only {len(paths)} paths"
    missing = [f"{p}{'/' if folder else ''}" for p, folder in paths
               if not (ROOT / p).exists() or folder != (ROOT / p).is_dir()]
    assert not missing, f"README.md's Layout names paths that do not exist: {missing}"


def test_layout_lists_every_script_and_core_module():
    listed = {str(p) for p, _ in layout_paths(readme())}
    expected = [f"experiments/{p.name}" for p in (ROOT / "experiments").glob("*.py") if p.name != "__init__.py"]
    expected += [f"gatejax/{p.name}" for p in (ROOT / "gatejax").glob("*.py") if p.name != "__init__.py"]
    expected += [f"gatejax/{p.name}" for p in (ROOT / "gatejax").iterdir() if (p / "__init__.py").is_file()]
    absent = sorted(set(expected) - listed)
    assert not absent, f"README.md's Layout leaves out: {absent}"


def test_readme_parsers():
    text = "\n".join([
        "```bash", "python -m experiments.a --x 1", "```", "Run `python -m benchmarks.b",
        "--y` or `python3 -m venv .venv`.", "## Layout", "```", "gatejax/   core",
        "  a.py, b.py   two", "  sub/   folder", "    c.py   in sub", "  d.py   back up", "docs/   d", "```",
    ])
    assert modules(text) == ["experiments.a", "benchmarks.b"]
    assert [(str(p), folder) for p, folder in layout_paths(text)] == [
        ("gatejax", True), ("gatejax/a.py", False), ("gatejax/b.py", False), ("gatejax/sub", True),
        ("gatejax/sub/c.py", False), ("gatejax/d.py", False), ("docs", True)]
    assert HASH.search("at 7c481b2 today") and not HASH.search("10000 steps, 160x120, 6.5e-14, defaced")
    assert LOAD.search("load 1.6 at the start") and LOAD.search("the load average") and not LOAD.search("loader")


def test_every_readme_command_answers_help():
    names = modules(readme())
    assert "experiments.sweep" in names and "pytest" in names, names
    ours = [n for n in names if n.split(".")[0] in PROJECT_PACKAGES]
    others = [n for n in names if n not in ours]
    env = {**os.environ, "GATEJAX_HEAP": "system", "JAX_PLATFORMS": "cpu", "PYTHONWARNINGS": "ignore"}
    procs = {name: subprocess.Popen([sys.executable, "-m", name, "--help"], cwd=ROOT, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name in others}
    run = subprocess.run([sys.executable, "-c", RUNNER, *ours], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    failures = []
    marker = [line for line in run.stdout.splitlines() if line.startswith("RESULTS ")]
    if not marker:
        pytest.fail(f"the --help runner did not finish (exit {run.returncode}):\n{run.stdout[-3000:]}\n"
                    f"{run.stderr[-3000:]}")
    for name, (code, usage, output) in json.loads(marker[-1][len("RESULTS "):]).items():
        if code != 0 or not usage:
            failures.append(f"python -m {name} --help: exit {code!r}, {'a' if usage else 'no'} usage line\n{output}")
    for name, proc in procs.items():
        output, _ = proc.communicate(timeout=120)
        if proc.returncode != 0 or "usage:" not in output.lower():
            failures.append(f"python -m {name} --help: exit {proc.returncode}\n{output[:800]}\n...\n{output[-1500:]}")
    assert not failures, "README.md commands whose --help fails:\n\n" + "\n\n".join(failures)
