"""The repository's layout rules: every module imports, no import cycle in plloc/, pipelines/
without sys.path edits and with one source of the data folder, the shipped training configs."""

import argparse
import ast
import importlib
import pkgutil
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# scripts for other virtual environments (LIMAP's, the official UPAL release's)
FOREIGN = {"pipelines.limap_runner", "pipelines.upal_runner"}


def _modules(package: str, folder: Path) -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages([str(folder)], prefix=package + "."))


def test_every_module_imports():
    """The fast subset (-m "not slow") reaches every module at least this far."""
    names = _modules("plloc", REPO / "plloc") + _modules("pipelines", REPO / "pipelines")
    assert "plloc.train.trainer" in names and "pipelines.common" in names
    for name in names:
        if name not in FOREIGN and not name.endswith("__main__"):  # (__main__ runs the CLI)
            importlib.import_module(name)


def _import_graph() -> dict[str, set[str]]:
    """plloc module -> the plloc modules it imports (at the top or inside functions)."""
    files = {}
    for p in (REPO / "plloc").rglob("*.py"):
        parts = p.relative_to(REPO).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    graph = {m: set() for m in files}
    for mod, path in files.items():
        package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = package[: len(package) - node.level + 1] if node.level else []
                target = ".".join([*base, *([node.module] if node.module else [])])
                found = [target, *(f"{target}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                found = [a.name for a in node.names]
            else:
                continue
            # a module's own packages are imported with it: not an edge of a cycle
            graph[mod] |= {t for t in found if t in files and t != mod and not mod.startswith(t + ".")}
    return graph


def test_no_import_cycle_in_plloc():
    graph = _import_graph()
    assert "plloc.shards" in graph["plloc.extract"] and "plloc.extract" in graph["plloc.distributed"]
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle = path[path.index(t) :] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t, [*path, t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_pipelines_import_no_path_and_name_the_data_folder_once():
    """Scripts import each other as modules of ``pipelines`` (python -m pipelines.NAME), never by
    editing sys.path; the data folder is named in one file of plloc/ + pipelines/."""
    sources = [*(REPO / "pipelines").rglob("*.py"), *(REPO / "pipelines").rglob("*.sh")]
    sources += [*(REPO / "plloc").rglob("*.py"), *(REPO / "pipelines").rglob("*.json")]
    edits = re.compile(r"sys\.path\.(insert|append|extend)|sys\.path\s*\+?=|PYTHONPATH")
    assert not [p.name for p in sources if edits.search(p.read_text())]
    names = ('"shared"', "shared/data")
    naming = [p.relative_to(REPO).as_posix() for p in sources if any(n in p.read_text() for n in names)]
    assert naming == ["plloc/runtime.py"], naming


def test_data_root_comes_from_one_place(monkeypatch, tmp_path):
    from pipelines import common
    from plloc.runtime import data_root

    monkeypatch.delenv("PLLOC_DATA", raising=False)
    assert data_root() == REPO.parent / "shared" / "data"
    monkeypatch.setenv("PLLOC_DATA", str(tmp_path))
    assert data_root() == tmp_path == common.data_root()
    ap = common.add_data_root(argparse.ArgumentParser())
    args = common.parse(ap, ["--data-root", str(tmp_path / "other")])
    assert common.data_path("x") == tmp_path / "other" / "x" and args.data_root == tmp_path / "other"
