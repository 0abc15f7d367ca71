"""jlearn's own source as the identity of what it computes: the files a module imports of
jlearn, transitively, and a hash of their contents.

One code identity for a job's results (jlearn.app.identity: the files its experiment's
module imports) and for the programs jlearn.runner.programs keeps on disk (every file that can
compute a number). The outside (results I/O, statistics, plots, the driving metrics, the
reports, the app) computes no number, so editing it keeps both; where the arm module is
among the files, its MJCF models are too (they become a program's constants).
"""

import ast
import functools
import hashlib
import os

ROOT = os.path.dirname(os.path.abspath(__file__))  # the jlearn package folder
# Files and folders (relative to ROOT) that only read, write or show results.
OUTSIDE = ("app", "report", "results.py", "__main__.py")
ARM = os.path.join("worlds", "arm.py")  # with it, the MJCF models beside it
MODELS = os.path.join("worlds", "models")


def _outside(rel: str) -> bool:
    return rel in OUTSIDE or rel.split(os.sep)[0] in OUTSIDE


@functools.lru_cache(maxsize=None)
def public(root: str = ROOT) -> dict:
    """The package's public names (jlearn.PUBLIC, read from its __init__.py): name -> the
    module it is, as parts below jlearn."""
    with open(os.path.join(root, "__init__.py"), "rb") as fh:
        tree = ast.parse(fh.read())
    for node in tree.body:
        names = [getattr(t, "id", None) for t in getattr(node, "targets", ())]
        if isinstance(node, ast.Assign) and names == ["PUBLIC"]:
            return {k: v.split(".")[1:] for k, v in ast.literal_eval(node.value).items()}
    return {}


def imports(rel: str, root: str = ROOT) -> list:
    """The jlearn source files that the file `rel` (relative to the package root) imports
    (a public name of the package, `from jlearn import lwpr`, as the module it is)."""
    pkg = rel.replace(os.sep, ".")[:-3].split(".")[:-1]  # the file's package, below jlearn
    if rel.endswith("__init__.py"):
        pkg = rel.replace(os.sep, ".").split(".")[:-2]
    with open(os.path.join(root, rel), "rb") as fh:
        tree = ast.parse(fh.read(), filename=rel)
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name.split(".")[1:] for a in node.names if a.name.split(".")[0] == "jlearn"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[:len(pkg) - node.level + 1] + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "jlearn":
                base = node.module.split(".")[1:]
            else:
                continue
            names.append(base)
            names += [base + [a.name] for a in node.names]
    found, aliases = [], public(root)
    for parts in names:
        if parts and parts[0] in aliases:
            parts = aliases[parts[0]] + parts[1:]
        for cand in (os.path.join(*parts, "__init__.py") if parts else "__init__.py",
                     os.path.join(*parts) + ".py" if parts else None):
            if cand and os.path.isfile(os.path.join(root, cand)):
                found.append(cand)
        for i in range(1, len(parts)):  # a package's __init__ runs on import of its module
            init = os.path.join(*parts[:i], "__init__.py")
            if os.path.isfile(os.path.join(root, init)):
                found.append(init)
    return found


def _every_module() -> list:
    out = []
    for d, dirs, names in os.walk(ROOT):
        dirs[:] = sorted(x for x in dirs if x != "__pycache__")
        out += [os.path.relpath(os.path.join(d, f), ROOT) for f in sorted(names) if f.endswith(".py")]
    return out


@functools.lru_cache(maxsize=None)
def files(entry: str | None = None, arm: str | None = None) -> tuple:
    """The files that determine what module file `entry` (relative to the package root;
    None: every module) computes: it and what it imports of jlearn, transitively, the
    outside left out, and, where the arm module is among them, the MJCF model of `arm`
    (every packaged model for None). The import graph is read once per process (parsing
    it costs 0.2-0.3 s); `digest` reads the files' contents at each call."""
    if entry is not None and not os.path.isfile(os.path.join(ROOT, entry)):
        raise ValueError(f"{entry!r} is not a module of jlearn ({ROOT})")
    seen, todo = set(), ([entry, "__init__.py"] if entry is not None else _every_module())
    while todo:
        rel = todo.pop()
        if rel in seen or _outside(rel):
            continue
        seen.add(rel)
        todo += imports(rel, ROOT)
    if ARM in seen:
        seen |= {os.path.join(MODELS, f) for f in os.listdir(os.path.join(ROOT, MODELS))
                 if f.endswith(".xml") and (arm is None or f == f"{arm}.xml")}
    return tuple(sorted(seen))


def digest(entry: str | None = None, arm: str | None = None) -> str:
    """sha256 (16 hex digits) of the names and contents of `files(entry, arm)`."""
    h = hashlib.sha256()
    for rel in files(entry, arm):
        h.update(rel.encode())
        with open(os.path.join(ROOT, rel), "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:16]
