"""scripts/check_structure.py finds import loops, long modules, long functions and product
imports of the research diagnostics (on trees of its own here), and the product has none
(``make lint`` runs it too)."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location(
    "check_structure", ROOT / "scripts/check_structure.py"
)
assert spec is not None and spec.loader is not None
cs = importlib.util.module_from_spec(spec)
sys.modules["check_structure"] = cs  # its dataclasses look their module up
spec.loader.exec_module(cs)


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


def test_a_loop_through_a_lazy_import_and_long_code_are_found(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(85))
    root = _tree(tmp_path, {
        "onboard/__init__.py": "",
        "onboard/a.py": "from onboard import b\n",
        "onboard/b.py": "def f():\n    from .c import g\n",
        "onboard/c.py": "import onboard.a\n\n\ndef g():\n" + body + "\n",
        "onboard/d.py": "from onboard.a import b\n" + "\n" * 460,
        "onboard/e.py": "import onboard.f\n",
        "onboard/f.py": 'if __name__ == "__main__":\n    from onboard.e import main\n',
        "sim/__init__.py": "",
        "sim/physics/kernel.py": "def cable_step():\n" + body + "\n",
    })  # fmt: skip
    r = cs.check(root)
    # d imports into it, no loop; f runs e as its program only
    assert r.loops == [["onboard.a", "onboard.b", "onboard.c"]]
    assert [m for m, _ in r.long_modules] == ["onboard.d"]
    assert [f for f, _ in r.long_functions] == ["onboard.c.g"]
    assert [f for f, _ in r.exempt] == ["sim.physics.kernel.cable_step"]  # the numba kernel
    assert not r.ok


def test_a_clean_tree_passes(tmp_path):
    root = _tree(tmp_path, {"onboard/__init__.py": "", "onboard/a.py": "import numpy\n",
                            "onboard/b.py": "from onboard.a import numpy\n"})  # fmt: skip
    r = cs.check(root)
    assert r.ok and r.loops == [] and r.long_functions == []


def test_the_product_does_not_import_the_research_diagnostics(tmp_path):
    root = _tree(tmp_path, {
        "toolchain/__init__.py": "",
        "toolchain/research/__init__.py": "",
        "toolchain/research/probe.py": "from toolchain import cli\n",
        "toolchain/cli.py": "def f():\n    from toolchain.research import probe\n",
        "toolchain/realise.py": "from toolchain.research.probe import main\n",
    })  # fmt: skip
    r = cs.check(root)
    # the shim of the old command may; the research package may import the product
    assert r.research_imports == [("toolchain.cli", "toolchain.research.probe")]
    assert not r.ok


def test_the_product_tree_meets_the_structure_check():
    r = cs.check(ROOT)
    assert r.ok, (r.loops, r.long_modules, r.long_functions, r.research_imports)
