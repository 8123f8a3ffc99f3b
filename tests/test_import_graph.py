"""The package boundaries the README describes, checked on the source tree (every import,
including those inside functions):

* only ``mob_builder/store/`` opens zarr;
* only ``pipeline/`` imports dask (and distributed);
* ``mob_builder`` never imports ``pipeline`` or ``hoi_controller``;
* ``hoi_controller`` imports of ``mob_builder`` are limited to its contract with the builder:
  ``conventions``, ``errors``, ``rotations``, ``canonical`` and ``store`` (and the package's
  ``__version__``), plus what running a controller needs: ``scene`` (the scenes agents move
  in), ``motion``, ``grid``, ``body``, ``process`` (the body's foot rest heights), ``resample``
  and ``corpora`` (reading start states from corpus files).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("mob_builder", "pipeline", "hoi_controller")
CONTROLLER_MAY_USE = ("conventions", "errors", "rotations", "canonical", "store", "scene", "motion", "grid", "body",
                      "corpora", "process", "resample")


def imports(path: Path, package: str | None = None) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import statement in ``path``, at any depth;
    relative imports are resolved against ``package`` (default: the file's own package)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    if package is None:
        package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.append((node.lineno, module))
            found += [(node.lineno, f"{module}.{alias.name}") for alias in node.names if module == "mob_builder"]
    return found


def sources(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


def violations(rule) -> list[str]:
    out = []
    for package in PACKAGES:
        for path in sources(package):
            rel = path.relative_to(REPO).as_posix()
            for line, module in imports(path):
                why = rule(rel, module)
                if why:
                    out.append(f"{rel}:{line}: imports {module} ({why})")
    return out


def top(module: str) -> str:
    return module.split(".")[0]


def test_the_tree_is_where_the_rules_look():
    assert all(sources(p) for p in PACKAGES)
    assert (REPO / "mob_builder" / "store").is_dir() and (REPO / "mob_builder" / "canonical").is_dir()


@pytest.mark.parametrize("rule", ["zarr", "dask", "builder", "controller"])
def test_import_rule(rule):
    def zarr_only_in_store(rel, module):
        return "only mob_builder/store/ opens zarr" if top(module) == "zarr" and not rel.startswith(
            "mob_builder/store/") else None

    def dask_only_in_pipeline(rel, module):
        return "only pipeline/ imports dask" if top(module) in ("dask", "distributed") and not rel.startswith(
            "pipeline/") else None

    def builder_stands_alone(rel, module):
        return "mob_builder must not depend on pipeline or hoi_controller" if rel.startswith(
            "mob_builder/") and top(module) in ("pipeline", "hoi_controller") else None

    def controller_contract(rel, module):
        if not rel.startswith("hoi_controller/") or top(module) != "mob_builder" or module == "mob_builder":
            return None
        part = module.split(".")[1]
        if part == "__version__" or part in CONTROLLER_MAY_USE:
            return None
        return f"hoi_controller may use only mob_builder.{{{', '.join(CONTROLLER_MAY_USE)}}}"

    check = {"zarr": zarr_only_in_store, "dask": dask_only_in_pipeline, "builder": builder_stands_alone,
             "controller": controller_contract}[rule]
    assert violations(check) == []


def test_the_checker_sees_imports_inside_functions_and_resolves_relative_ones(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f():\n    import zarr\n    from . import reader\n    from ..canonical import features\n")
    assert [m for _, m in imports(path, "mob_builder.store")] == ["zarr", "mob_builder.store",
                                                                 "mob_builder.canonical"]
