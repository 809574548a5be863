"""No seed comes from ``hash()``: ``hash`` of a str (or a tuple holding one) changes from
process to process with PYTHONHASHSEED, so such a seed is not reproducible."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("gatejax", "tests", "experiments", "benchmarks")
RNG_CALLS = {"default_rng", "PRNGKey", "key", "seed", "RandomState", "SeedSequence", "Generator",
             "Random", "fold_in", "manual_seed", "set_seed"}


def _name(func):
    return func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")


def hash_seeds(source: str) -> list[int]:
    """Lines of ``hash(...)`` calls that make a seed: inside the arguments of a random
    generator / key / seed call, assigned to a name with seed, rng or key in it, or hashing
    a literal tuple, list or string."""
    tree = ast.parse(source)
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    lines = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "hash"):
            continue
        literal = any(isinstance(a, (ast.Tuple, ast.List, ast.JoinedStr)) or
                      (isinstance(a, ast.Constant) and isinstance(a.value, (str, bytes))) for a in node.args)
        up, seeded = parents.get(node), False
        while up is not None and not seeded:
            if isinstance(up, ast.Call) and _name(up.func) in RNG_CALLS:
                seeded = True
            elif isinstance(up, (ast.Assign, ast.AnnAssign, ast.keyword)):
                targets = getattr(up, "targets", None) or [getattr(up, "target", None)]
                names = [up.arg] if isinstance(up, ast.keyword) else [getattr(t, "id", "") for t in targets]
                seeded = any(w in (n or "").lower() for n in names for w in ("seed", "rng", "key"))
            up = parents.get(up)
        if literal or seeded:
            lines.append(node.lineno)
    return sorted(lines)


def test_the_detector_finds_hash_seeds_and_spares_other_hashes():
    bad = (
        "rng = np.random.default_rng(hash((model, period)) % 2**32)\n"
        "k = jax.random.PRNGKey(abs(hash(name)))\n"
        "seed = hash(label) & 0xFFFF\n"
        "x = hash('fixed')\n"
        "f(seed=hash(s))\n"
    )
    assert hash_seeds(bad) == [1, 2, 3, 4, 5]
    fine = "assert hash(back) == hash(cfg)\nrng = np.random.default_rng([seed, index])\nd = {hash(x): 1}\n"
    assert hash_seeds(fine) == []


def test_no_seed_comes_from_hash():
    found = []
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for line in hash_seeds(path.read_text(encoding="utf-8")):
                found.append(f"{path.relative_to(ROOT)}:{line}")
    assert not found, (
        "seeds from hash() change with PYTHONHASHSEED; derive them from the values, e.g. "
        f"np.random.default_rng([index, ...]) or a zlib.crc32 of the bytes: {found}"
    )
