"""The documentation's examples run: docs/api.md's Python blocks, in order, as one script."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(encoding="utf-8"), flags=re.S | re.M)


def test_api_examples_run(tmp_path, monkeypatch, capsys):
    blocks = python_blocks(DOCS / "api.md")
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "docs_api"}
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"docs/api.md block {i + 1}", "exec"), namespace)
        except Exception as exc:  # name the block that failed
            pytest.fail(f"docs/api.md block {i + 1} failed: {type(exc).__name__}: {exc}")
    out = capsys.readouterr().out
    assert "MirrorBall(" in out and "needs 'K'" in out
    assert (tmp_path / "composite.png").is_file() and (tmp_path / "sky-products" / "maps.json").is_file()


PACKAGES = ("processing", "processing.hdr", "processing.probe", "processing.sphere", "processing.bake",
            "processing.formats", "processing.daemon", "drivers", "sim", "rig.calibration")


@pytest.mark.parametrize("package", PACKAGES)
def test_the_package_exports_resolve_and_import_lazily(package):
    import subprocess
    import sys

    # In a fresh interpreter: importing the package loads none of its stages (nor numpy), and
    # every name it exports then resolves.
    code = (f"import sys, importlib; m = importlib.import_module({package!r}); "
            "assert 'numpy' not in sys.modules, sorted(k for k in sys.modules if k.startswith(('processing', 'rig'))); "
            "[getattr(m, n) for n in m.__all__]; print(len(m.__all__))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) >= 4


def test_the_readme_layout_names_every_module_of_the_tree():
    root = DOCS.parent
    text = (root / "README.md").read_text(encoding="utf-8")
    layout = text[text.index("## Layout"):]
    diagram = layout[layout.index("```"):layout.index("```", layout.index("```") + 3)]
    words = set(re.findall(r"[a-z_0-9]+", diagram))
    missing = []
    for top in ("processing", "rig", "drivers", "sim"):
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root)
            if any(part.startswith(("_", ".")) for part in rel.parts[1:]) or "shaders" in rel.parts:
                continue  # private modules, __init__ and __main__
            if path.stem not in words:
                missing.append(str(rel))
        for pkg in sorted(p for p in (root / top).iterdir() if (p / "__init__.py").is_file()):
            if f"{pkg.name}/" not in diagram:
                missing.append(f"{pkg.relative_to(root)}/")
    assert not missing, f"README's layout diagram does not name: {', '.join(missing)}"
