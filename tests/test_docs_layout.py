"""docs/ARCHITECTURE.md's layout is the project's map: it must name every module there is and no
module that is not (a session found it listing realtime/wordtrack.py and generator.py, long gone,
and missing eleven that exist)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
PY_NAME = re.compile(r"\b\w+\.py\b")


def _layout_block(text: str) -> str:
    after = text.split("## Layout", 1)[1]
    return after.split("```")[1]


def _package_modules() -> set[str]:
    return {p.name for package in ("model", "realtime") for p in (ROOT / package).rglob("*.py")
            if p.name != "__init__.py"}


def _tree_modules() -> set[str]:
    skip = {".venv", "node_modules", ".git"}
    return {p.name for p in ROOT.rglob("*.py") if not skip & set(p.relative_to(ROOT).parts)}


def test_the_layout_names_every_module_of_the_two_packages():
    named = set(PY_NAME.findall(_layout_block(ARCHITECTURE.read_text(encoding="utf-8"))))
    missing = sorted(_package_modules() - named)
    assert not missing, f"docs/ARCHITECTURE.md's layout does not name {missing}"


def test_every_python_file_the_architecture_names_exists():
    named = set(PY_NAME.findall(ARCHITECTURE.read_text(encoding="utf-8")))
    gone = sorted(named - _tree_modules())
    assert not gone, f"docs/ARCHITECTURE.md names {gone}, which are not in the tree"
