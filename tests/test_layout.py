"""The code's layout: small modules, no import circle inside a package, `tuning` above `afmjax`,
and the docs' tables rendered from the experiments' records."""

import ast
import json
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("afmjax", "tuning")
MAX_LINES = 600


def _modules(package):
    for folder, _, files in os.walk(os.path.join(ROOT, package)):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                yield rel.removesuffix(".__init__"), path


def _imports(module, path):
    """The modules of afmjax and tuning that ``module`` imports at import time: at its top level
    and under ``if TYPE_CHECKING`` (imports inside functions are deferred and form no circle)."""
    tree = ast.parse(open(path).read())
    is_package = path.endswith("__init__.py")
    base = module.split(".") if is_package else module.split(".")[:-1]
    nodes = list(tree.body)
    nodes += [n for node in tree.body if isinstance(node, ast.If) for n in node.body]
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            parts = base[: len(base) - node.level + 1] if node.level else []
            target = ".".join(parts + ([node.module] if node.module else []))
            out.add(target)
            out |= {f"{target}.{a.name}" for a in node.names}
    return {m for m in out if m.split(".")[0] in PACKAGES}


@pytest.mark.parametrize("package", PACKAGES)
def test_no_module_over_the_size_limit(package):
    sizes = {m: sum(1 for _ in open(p)) for m, p in _modules(package)}
    assert all(n <= MAX_LINES for n in sizes.values()), {m: n for m, n in sizes.items() if n > MAX_LINES}


def test_no_import_circle_and_afmjax_never_imports_tuning():
    paths = dict(m for pkg in PACKAGES for m in _modules(pkg))
    imports = {m: _imports(m, p) for m, p in paths.items()}
    assert not [m for m in imports if m.startswith("afmjax") and any(i.startswith("tuning") for i in imports[m])]
    # modules only: a package's __init__ gathers its submodules by design
    plain = {m for m, p in paths.items() if not p.endswith("__init__.py")}
    graph = {m: sorted(i for i in imports[m] if i in plain and i != m) for m in plain}
    done, path = set(), []

    def visit(m):
        if m in path:
            raise AssertionError("import circle: " + " -> ".join(path[path.index(m) :] + [m]))
        if m in done:
            return
        path.append(m)
        for d in graph[m]:
            visit(d)
        path.pop()
        done.add(m)

    for m in sorted(graph):
        visit(m)


def test_docs_tables_render_from_records(tmp_path, monkeypatch):
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    try:
        import render_docs
    finally:
        sys.path.pop(0)
    meta = {"time": "2026-01-02 03:04:05", "machine": "Linux-x", "cpus": 2, "python": "3.11", "jax": "0.1"}
    rows = [{"method": "a", "ns_per_step": 12.3456, "xla": "afmjax"}, {"method": "b", "ns_per_step": None}]
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "bench_simulate.json").write_text(json.dumps({"meta": meta, "rows": rows}))
    readme = tmp_path / "README.md"
    readme.write_text(f"x\n{render_docs.MARK[0]}\nold\n{render_docs.MARK[1]}\ny\n")
    done = render_docs.render(str(tmp_path / "results"), str(tmp_path / "out"), str(readme))
    assert done == ["bench_simulate.json"]
    text = (tmp_path / "out" / "bench_simulate.md").read_text()
    assert "| a | afmjax | 12.35 | - | - |" in text and "| b | - | - | - | - |" in text
    assert "2026-01-02 03:04:05" in text and "Linux-x" in text and "jax 0.1" in text
    assert "old" in readme.read_text()  # only the tuning record rewrites the README's table
