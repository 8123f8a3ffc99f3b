"""Cross-references in docstrings and comments point at things that exist.

A reference such as :mod:`mob_builder.canonical.geometry` or :func:`~mob_builder.demo.planting.plant`
to one of the project's packages must name an importable module, or an attribute reachable
from one, so a moved or renamed module cannot leave its old name behind in the prose.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("mob_builder", "pipeline", "hoi_controller")
REFERENCE = re.compile(r":(?:mod|func|class|data|meth|attr|exc):`~?((?:%s)(?:\.\w+)*)`" % "|".join(PACKAGES))


def references() -> list[tuple[str, str]]:
    """(``file:line``, dotted target) of every qualified reference in the packages' sources."""
    out = []
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            for number, line in enumerate(path.read_text().splitlines(), 1):
                out += [(f"{path.relative_to(REPO)}:{number}", m.group(1)) for m in REFERENCE.finditer(line)]
    return out


def resolves(target: str) -> bool:
    parts = target.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        try:
            for name in parts[cut:]:
                obj = getattr(obj, name)
        except AttributeError:
            return False
        return True
    return False


def test_every_qualified_reference_resolves():
    found = references()
    assert len(found) > 10  # the pattern still matches the project's reference style
    broken = [f"{where}: {target}" for where, target in found if not resolves(target)]
    assert not broken, "references to nothing:\n" + "\n".join(broken)
