"""Every document the project cites is in the repository, with the sections it cites.

The code, configs, sweeps, benchmarks, READMEs and docs cite documents by file name
(`reach-protocol.md`, `docs/lwpr-algorithm.md`, `results/reach/README.md`) and sections
of the design documents in docs/ by heading or step, in these forms:

    drive-design.md, "World"                 a heading of the named document
    (doc, "Prediction")                      a heading of the file's own document
    (doc, "Distance-metric update", step 3d)
    (doc, step 3b)  (doc, steps 3a-3f)       a step of the file's own document
    protocol step 2-3   # Step 4: ...        a step, in a comment or a docstring

A file's own documents are the docs/ documents it names (a document is its own), else
those its package's __init__.py names. A heading label is found where a heading of the
document starts with it; a step label where a heading names "Step <label>". Pure
Python, no JAX.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
SCANNED = [
    ("jlearn", (".py", ".xml", ".yaml", ".md")),
    ("configs", (".yaml",)),
    ("sweeps", (".yaml", ".md")),
    ("benchmarks", (".py", ".sh")),
    ("docs", (".md",)),
]

# A cited name: an optional relative path, then NAME.md; not part of an absolute path, a
# template (f-strings, shell variables) or a glob.
_NAME = re.compile(r"(?<![\w./${}*-])((?:[\w.-]+/)*[\w-]+\.md)\b")
_LABELS = r"(\d+[a-z]?(?:\s*(?:-|,|and)\s*\d+[a-z]?)*)(?![\w]|\.\d)"
_QUOTED = r'"([^"]+)"'
# After a cited name: , "Heading" [, step X]  |  step X
_AFTER_NAME = re.compile(r'\s*,\s*' + _QUOTED + r'(?:\s*,\s*steps?\s+' + _LABELS + ')?'
                         r'|\s*,?\s*steps?\s+' + _LABELS)
# The file's own document: (doc, "Heading"[, step X]) (a parenthesis, not a call's arguments:
# f(protocol, "loop")) and (doc | protocol)[,] [update] step X
_OWN_QUOTED = re.compile(r'(?<![\w.])\((?:doc|protocol),\s*' + _QUOTED
                         + r'(?:\s*,\s*steps?\s+' + _LABELS + ')?')
_STEP = re.compile(r"\b[Ss]teps?\s+" + _LABELS)
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def scanned_files() -> list[Path]:
    """The files whose citations are checked: jlearn/, configs/, sweeps/, benchmarks/ and
    docs/ (by extension), README.md and every README.md under results/."""
    out = []
    for top, exts in SCANNED:
        for dirpath, dirnames, files in os.walk(ROOT / top):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith((".", "__")))
            out += [Path(dirpath) / f for f in sorted(files) if f.endswith(exts)]
    out.append(ROOT / "README.md")
    out += sorted((ROOT / "results").rglob("README.md"))
    return out


def flat(text: str) -> str:
    """text as one line: line breaks with the comment markers that continue them
    (#, //, leading *) collapsed to one space, so that a citation may span lines."""
    return re.sub(r"\s*\n\s*(?:(?:#|//|\*)+\s+)?", " ", text)


def headings(text: str) -> list[str]:
    """The Markdown headings of text (outside fenced code), backticks removed."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        m = None if fenced else _HEADING.match(line)
        if m:
            out.append(m.group(2).replace("`", "").strip())
    return out


def expand(labels: str) -> list[str]:
    """'3a-3f' -> 3a..3f, '2-3' -> 2, 3, '2 and 4' -> 2, 4, '3b' -> 3b."""
    out = []
    for part in re.split(r"\s*(?:,|and)\s*", labels.strip()):
        ends = [e.strip() for e in part.split("-")]
        if len(ends) == 2:
            (n0, l0), (n1, l1) = (re.fullmatch(r"(\d+)([a-z]?)", e).groups() for e in ends)
            if n0 == n1 and l0 and l1:
                out += [n0 + chr(c) for c in range(ord(l0), ord(l1) + 1)]
            elif not l0 and not l1:
                out += [str(i) for i in range(int(n0), int(n1) + 1)]
            else:
                out += ends
        else:
            out.append(ends[0])
    return out


def has_heading(heads: list[str], label: str) -> bool:
    """A heading starts with label (case and spacing ignored)."""
    want = " ".join(label.split()).lower()
    return any(" ".join(h.split()).lower().startswith(want) for h in heads)


def has_step(heads: list[str], step: str) -> bool:
    """A heading names 'Step <step>' (Step 3 is not Step 3a)."""
    pat = re.compile(r"\bstep\s+" + re.escape(step) + r"(?![0-9a-z])", re.IGNORECASE)
    return any(pat.search(h) for h in heads)


def generated(name: str) -> bool:
    """A name that is a command's output, not a citation: under outputs/ (git-ignored), or
    with a placeholder folder (`OUTDIR/x.md`, `DIR/report.md`)."""
    parts = name.split("/")[:-1]
    return bool(parts) and (parts[0] == "outputs" or any(re.fullmatch(r"[A-Z_]+", p)
                                                         for p in parts))


def resolve(name: str, where: Path, root: Path = ROOT) -> Path | None:
    """The file a cited name means: a path from the repository root or from the citing
    file's folder; a bare name in docs/, the citing folder, or a committed output under
    results/ (a report's report.md, a run's metrics.md); None if there is none."""
    cands = [root / name, where.parent / name]
    if "/" not in name:
        cands.append(root / "docs" / name)
    for c in cands:
        if c.is_file():
            return c
    if "/" not in name and (root / "results").is_dir():
        for c in (root / "results").rglob(name):
            if c.is_file():
                return c
    return None


def citations(path: Path, text: str, root: Path = ROOT):
    """(cited names, section citations) of one file. Section citations are
    (doc names, kind 'heading' | 'step', label, context): the label must be found in one
    of the docs (docs/ names)."""
    t = flat(text)
    docs = root / "docs"
    names = [m.group(1) for m in _NAME.finditer(t) if not generated(m.group(1))]
    named = sorted({os.path.basename(n) for n in names
                    if (docs / os.path.basename(n)).is_file()
                    and resolve(n, path, root) == docs / os.path.basename(n)})
    own = list(named)
    if path.parent == docs:
        own.append(path.name)
    pkg = path.parent
    while not own and (pkg / "__init__.py").is_file() and pkg != root:
        init = pkg / "__init__.py"
        if init != path:
            own = sorted({os.path.basename(m.group(1)) for m in _NAME.finditer(init.read_text())
                          if (docs / os.path.basename(m.group(1))).is_file()})
        pkg = pkg.parent
    sections = []

    def ctx(m):
        return t[max(0, m.start() - 30):m.end() + 10]

    for m in _NAME.finditer(t):
        n = os.path.basename(m.group(1))
        if resolve(m.group(1), path, root) != docs / n:
            continue
        a = _AFTER_NAME.match(t, m.end())
        if not a:
            continue
        if a.group(1):
            sections.append(([n], "heading", a.group(1), ctx(a)))
        for lab in (a.group(2), a.group(3)):
            if lab:
                sections += [([n], "step", s, ctx(a)) for s in expand(lab)]
    for m in _OWN_QUOTED.finditer(t):
        sections.append((own, "heading", m.group(1), ctx(m)))
    for m in _STEP.finditer(t):
        sections += [(own, "step", s, ctx(m)) for s in expand(m.group(1))]
    return names, sections


def problems(files, root: Path = ROOT) -> list[str]:
    """Every missing cited document and missing cited section, one line each."""
    out = []
    heads = {}
    for path in files:
        text = path.read_text(errors="replace")
        names, sections = citations(path, text, root)
        rel = path.relative_to(root)
        for n in names:
            if resolve(n, path, root) is None:
                out.append(f"{rel}: cites {n}, which the repository does not hold")
        for docs, kind, label, context in sections:
            if not docs:
                if kind == "heading":
                    out.append(f"{rel}: cites {label!r} of its doc, but names no document "
                               f"in docs/ (...{context}...)")
                continue
            found = False
            for d in docs:
                if d not in heads:
                    heads[d] = headings((root / "docs" / d).read_text())
                found |= (has_heading if kind == "heading" else has_step)(heads[d], label)
            if not found:
                what = f'"{label}"' if kind == "heading" else f"step {label}"
                out.append(f"{rel}: cites {what} of {' or '.join(docs)}, which has no such "
                           f"heading (...{context}...)")
    return out


def test_every_cited_document_and_section_exists():
    files = scanned_files()
    assert len(files) > 50
    found = problems(files)
    assert not found, "\n".join(found)


def test_the_design_documents_are_cited_and_present():
    """The four design documents the code is written against exist and are cited."""
    cited = set()
    for path in scanned_files():
        if path.parent != DOCS:
            cited |= {os.path.basename(n) for n in citations(path, path.read_text())[0]}
    for name in ("lwpr-algorithm.md", "reach-protocol.md", "drive-design.md",
                 "architecture.md", "learners.md", "reach_pose.md"):
        assert (DOCS / name).is_file(), name
        assert name in cited, name


def test_parser_reads_the_citation_forms(tmp_path):
    """The checker finds each form the code uses, and reports what is missing."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "algo.md").write_text(
        "# Algo\n\n## Parameters and defaults\n\n### Step 2: activations\n\n"
        "### Step 3: learning\n\n#### Step 3a: means\n\n#### Step 3b: PLS\n\n"
        "```\n# Step 9: inside a code block, not a heading\n```\n")
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text('"""Implements docs/algo.md."""\n')
    good = pkg / "good.py"
    good.write_text('"""The rule (docs/algo.md,\n"Parameters and defaults"); steps 3a-3b."""\n'
                    "# Step 2: activations (doc, step 3)\nx = 0.05  # a step 0.05 apart\n"
                    "y = run(protocol, \"loop\")  # (doc, \"Parameters and defaults\")\n")
    other = pkg / "other.py"  # names no document: its package's
    other.write_text("# (doc, step 9) and algo.md, \"Missing heading\"\n"
                     "# Step 3c: not in the doc\nsee = 'nowhere.md'\n"
                     "path = f'{name}.md'; p2 = '/tmp/x.md'; g = 'results/*_gpu.md'\n"
                     "# writes OUTDIR/table_gpu.md and outputs/reports/report.md\n")
    assert problems([good], tmp_path) == []
    names, sections = citations(good, good.read_text(), tmp_path)
    assert names == ["docs/algo.md"]
    assert sorted((k, lab) for _, k, lab, _ in sections) == [
        ("heading", "Parameters and defaults"), ("heading", "Parameters and defaults"),
        ("step", "2"), ("step", "3"), ("step", "3a"), ("step", "3b")]
    bad = problems([other], tmp_path)
    assert len(bad) == 4, bad
    assert any("nowhere.md" in b for b in bad)
    assert any("step 9" in b for b in bad)
    assert any("step 3c" in b for b in bad)
    assert any('"Missing heading"' in b for b in bad)


def test_expand_ranges():
    assert expand("3a-3f") == ["3a", "3b", "3c", "3d", "3e", "3f"]
    assert expand("2-3") == ["2", "3"]
    assert expand("2 and 4") == ["2", "4"]
    assert expand("4") == ["4"]
