"""The layout: imports run one way, from the shared root up to the CLI (README "Layout").

Every import is counted, those inside functions too: a lazy import is still a
dependency, and a cycle through one is still a cycle.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

# Lowest first. A module may import from its own layer and the layers before it.
LAYERS = ("facecast", "facecast.plugins", "facecast.corpus", "facecast.model", "facecast.codec",
          "facecast.track", "facecast.enrol", "facecast.net", "facecast.web", "facecast.player", "facecast.speech",
          "facecast.perceptual", "facecast.evaluation", "facecast.cli")
# The entry point of ``python -m facecast`` is the CLI's, though it sits in the root folder.
PLACED = {"facecast.__main__": "facecast.cli"}


def package_folder(package: str) -> Path:
    spec = importlib.util.find_spec(package)
    assert spec is not None and spec.submodule_search_locations, package
    return Path(list(spec.submodule_search_locations)[0])


def module_files() -> dict[str, Path]:
    """Every module of every layer, by its dotted name."""
    mods = {}
    for package in LAYERS:
        for f in sorted(package_folder(package).glob("*.py")):
            mods[package if f.stem == "__init__" else f"{package}.{f.stem}"] = f
    return mods


def lazy_exports_of(tree: ast.Module, package: str) -> dict[str, str]:
    """name -> module of a package ``__init__`` that exports through ``lazy_exports``."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "lazy_exports":
            table = ast.literal_eval(node.args[1])
            return {name: package + module for module, names in table.items() for name in names}
    return {}


def imports_of(name: str, path: Path, known: set[str], exports: dict[str, dict[str, str]]) -> set[str]:
    """The facecast modules that ``name`` imports anywhere in its text."""
    tree = ast.parse(path.read_text())
    is_package = path.stem == "__init__"
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                module = ".".join(base + ([module] if module else []))
            found.add(module)
            for a in node.names:
                found.add(f"{module}.{a.name}")                  # a submodule by name
                found.add(exports.get(module, {}).get(a.name, ""))  # a lazy export's home
    return {m for m in found if m in known and m != name}


def import_graph() -> dict[str, set[str]]:
    files = module_files()
    exports = {}
    for name, path in files.items():
        if path.stem == "__init__":
            exports[name] = lazy_exports_of(ast.parse(path.read_text()), name)
    known = set(files)
    return {name: imports_of(name, path, known, exports) for name, path in files.items()}


def layer_of(module: str) -> int:
    module = PLACED.get(module, module)
    return max(i for i, layer in enumerate(LAYERS) if module == layer or module.startswith(layer + "."))


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted((a, b) for a, deps in graph.items() for b in deps if layer_of(b) > layer_of(a))


def test_no_import_cycle():
    found = cycles(import_graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_imports_follow_the_layer_order():
    bad = upward_imports(import_graph())
    assert not bad, "imports against the layer order: " + ", ".join(f"{a} -> {b}" for a, b in bad)


def test_every_package_is_a_layer():
    """A package the project installs must be placed in the order, or the checks skip it."""
    tomllib = pytest.importorskip("tomllib")
    pyproject = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    setuptools = pyproject["tool"]["setuptools"]
    assert set(setuptools["packages"]) == set(LAYERS)
    assert set(setuptools["package-dir"]) == set(LAYERS)
    # and no subsystem hides as a subpackage of the root (each is a top-level folder)
    assert not [p.name for p in package_folder("facecast").iterdir() if (p / "__init__.py").exists()]


def test_the_checks_catch_the_old_cycle():
    """The cycle the layout replaced (model -> rate control -> evaluation -> ... -> model)
    and its upward edges are found when put back into today's graph."""
    graph = {k: set(v) for k, v in import_graph().items()}
    old = [("facecast.model.combined", "facecast.codec.ratecontrol"),
           ("facecast.codec.ratecontrol", "facecast.evaluation.reconstruct"),
           ("facecast.evaluation.reconstruct", "facecast.evaluation.codec"),
           ("facecast.evaluation.codec", "facecast.track.video")]
    for a, b in old:
        graph[a].add(b)
    assert any({"facecast.model.combined", "facecast.codec.ratecontrol",
                "facecast.evaluation.codec", "facecast.track.video"} <= set(c) for c in cycles(graph))
    bad = upward_imports(graph)
    assert ("facecast.model.combined", "facecast.codec.ratecontrol") in bad
    assert ("facecast.codec.ratecontrol", "facecast.evaluation.reconstruct") in bad


# What decoding a stream needs: the bitstream, its range coder and shared numbers, the
# error tree and the per-frame type. No encoder, no model, no OpenCV, PyAV or SciPy.
DECODER_NEEDS = {"facecast", "facecast.lazy", "facecast.errors", "facecast.params", "facecast.codec",
                 "facecast.codec.bitstream", "facecast.codec.entropy", "facecast.codec.quantise"}


@pytest.mark.parametrize("module", ["facecast.codec.bitstream", "facecast.codec"])
def test_importing_the_decoder_loads_only_what_decoding_needs(module):
    code = ("import sys, json; import {m}; from facecast.codec import Decoder; "
            "print(json.dumps(sorted(sys.modules)))").format(m=module)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    loaded = set(json.loads(done.stdout))
    assert {m for m in loaded if m == "facecast" or m.startswith("facecast.")} == DECODER_NEEDS
    assert not loaded & {"cv2", "av", "scipy", "zmq", "msgpack", "matplotlib"}
