"""The package's layers (docs/architecture.md, "Who may import what"): every import of jlearn
in jlearn/ goes down the layers, and the public names are the modules they name.

Pure Python, no JAX: the imports are read from the source (jlearn.source.imports), every
import of a file, those inside functions too."""

import importlib
import os
import subprocess
import sys

import pytest

import jlearn
from jlearn import source

# A module's layer: its top folder below jlearn, or what a top-level file is.
TOP = {"reach.py": "experiments", "reach_pose.py": "experiments", "source.py": "source",
       "results.py": "outside", "plain.py": "outside", "__main__.py": "outside",
       "app": "outside", "report": "outside", "__init__.py": "package"}
# The layers each layer may import besides its own (and the package's __init__).
MAY = {
    "codegen": set(),
    "learners": {"codegen"},
    "worlds": set(),
    "control": {"worlds"},
    "protocols": {"learners", "control", "worlds"},
    "runner": {"learners", "source"},
    "experiments": {"protocols", "runner"},
    "source": set(),
    "outside": {"codegen", "learners", "worlds", "control", "protocols", "runner",
                "experiments", "source"},
}
# Where the code is not there yet: the driving scenario batches its seeds itself (the
# runner's lanes) and tabulates its phases (the driving report's metrics).
EXCEPTIONS = {("protocols/drive.py", "runner"), ("protocols/drive.py", "outside")}


def layer(rel: str) -> str:
    top = rel.split(os.sep)[0]
    return TOP.get(top, top)


def test_every_module_is_in_a_layer():
    layers = {layer(rel) for rel in source._every_module()}
    assert layers == set(MAY) | {"package"}, sorted(layers)


def test_imports_go_down_the_layers():
    bad, used = [], set()
    for rel in source._every_module():
        for dep in source.imports(rel):
            a, b = layer(rel), layer(dep)
            if a == b or b == "package":
                continue
            if (rel, b) in EXCEPTIONS:
                used.add((rel, b))
            elif b not in MAY[a]:
                bad.append(f"{rel} ({a}) imports {dep} ({b})")
    assert not bad, bad
    assert used == EXCEPTIONS  # an exception the code no longer needs is taken out


def test_layer_rule_catches_an_upward_import(tmp_path):
    """A world that imported a learner would be told apart (the rule above can fail)."""
    pkg = tmp_path / "jlearn"
    (pkg / "worlds").mkdir(parents=True)
    (pkg / "learners").mkdir()
    (pkg / "__init__.py").write_text(open(os.path.join(source.ROOT, "__init__.py")).read())
    for d in ("worlds", "learners"):
        (pkg / d / "__init__.py").write_text("")
    (pkg / "learners" / "mlp.py").write_text("")
    (pkg / "worlds" / "arm.py").write_text("from jlearn import mlp\n")
    got = source.imports(os.path.join("worlds", "arm.py"), str(pkg))
    assert os.path.join("learners", "mlp.py") in got
    assert layer(os.path.join("learners", "mlp.py")) not in MAY[layer("worlds/arm.py")]


@pytest.mark.parametrize("name", sorted(jlearn.PUBLIC))
def test_public_names_are_their_modules(name):
    module = importlib.import_module(jlearn.PUBLIC[name])
    assert getattr(jlearn, name) is module
    ns = {}
    exec(f"from jlearn import {name} as m", ns)
    assert ns["m"] is module
    # the code identity reads the same names (from the source, without importing jlearn)
    assert source.public()[name] == jlearn.PUBLIC[name].split(".")[1:]


def test_an_unknown_name_is_an_attribute_error_naming_it():
    with pytest.raises(AttributeError, match="'nope'"):
        jlearn.nope  # noqa: B018


def test_importing_the_package_imports_no_jax():
    code = "import jlearn, sys; sys.exit('jax' in sys.modules)"
    env = dict(os.environ, PYTHONPATH=os.path.dirname(source.ROOT))
    assert subprocess.run([sys.executable, "-c", code], env=env).returncode == 0
