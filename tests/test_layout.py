"""The package's architecture, checked: each layer imports only the layers below it, and no
module imports another module's private (``_name``) names. See docs/architecture.md."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "siloflow"

# Lowest first. A module may import from its own layer or any layer listed before it.
LAYERS = [
    {"errors", "progress", "interrupt", "theory", "_engine"},
    {"scenario", "io"},        # validation reads start states; readers resolve recorded scenarios
    {"models"},
    {"run", "analysis"},
    {"plot"},
    {"report", "bridges"},
    {"cli", "__main__"},
]
RANK = {name: k for k, layer in enumerate(LAYERS) for name in layer}


def modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        yield path, parts


def imports(path):
    """(line, imported module, names) of every siloflow import in a file, at any depth."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                raise AssertionError(f"{path}:{node.lineno}: relative import; write siloflow.x.y")
            if node.module and (node.module == "siloflow" or node.module.startswith("siloflow.")):
                yield node.lineno, node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("siloflow"):
                    yield node.lineno, a.name, []


def layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_no_private_names_cross_modules():
    bad = []
    for path, parts in modules():
        own = "siloflow." + ".".join(p for p in parts if p != "__init__")
        for line, module, names in imports(path):
            for n in names:
                if n.startswith("_") and n not in ("__version__", "_engine") and module != own:
                    bad.append(f"{path.relative_to(PACKAGE)}:{line}: from {module} import {n}")
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def test_layers_import_only_downwards():
    bad = []
    for path, parts in modules():
        if parts[0] == "__init__":
            continue
        here = RANK.get(parts[0])
        assert here is not None, f"{path}: module {parts[0]!r} has no layer in tests/test_layout.py"
        for line, module, names in imports(path):
            targets = [layer_of(module)] if layer_of(module) != "__init__" else names
            for target in targets:
                if target == "__version__":
                    continue
                rank = RANK.get(target)
                assert rank is not None, f"{path}:{line}: {module} has no layer"
                if rank > here:
                    bad.append(f"{path.relative_to(PACKAGE)}:{line}: {parts[0]} (layer {here}) imports "
                               f"{module} (layer {rank})")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_checks_can_fail(tmp_path):
    """The lint catches what it is for (on a throw-away file, not the package)."""
    f = tmp_path / "m.py"
    f.write_text("from siloflow.report.compare import _cell\nfrom siloflow.plot.style import pyplot\n")
    found = list(imports(f))
    assert found[0] == (1, "siloflow.report.compare", ["_cell"])
    assert RANK[layer_of(found[1][1])] > RANK["io"]


def test_engine_stub_matches_the_compiled_module():
    """_engine.pyi names the same classes, functions and keyword arguments as the engine."""
    import re

    from siloflow import _engine

    stub = ast.parse((PACKAGE / "_engine.pyi").read_text(encoding="utf-8"))
    declared = {}
    for node in stub.body:
        if isinstance(node, ast.FunctionDef):
            declared[node.name] = node
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                    declared[node.name] = item
    compiled = {n for n in dir(_engine) if not n.startswith("_") and callable(getattr(_engine, n))}
    assert compiled == set(declared), f"stub and engine differ: {compiled ^ set(declared)}"
    for name, fn in declared.items():
        sig = getattr(_engine, name).__text_signature__
        engine_args = [a for a in re.findall(r"(\w+)(?==|,|\))", sig) if a not in ("self", "type")]
        stub_args = [a.arg for a in fn.args.posonlyargs + fn.args.args + fn.args.kwonlyargs if a.arg != "self"]
        assert engine_args == stub_args, f"{name}: engine {engine_args} vs stub {stub_args}"
        # the engine holds no defaults of its own (the scenario schema does)
        assert "=" not in sig, f"{name}{sig}: a default in the binding"
