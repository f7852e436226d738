"""The sensor table has one writer on the robot's path (``docs/architecture.md``, "The seams"):
``onboard.busio.BusIO`` changes it, through the table's own methods; the service and the
controller only read it. The simulator's onboard-sensing evaluation fills its own table through
``SensorTable.take_readings``. Checked on the source, so a new writer shows before it races."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WRITERS = {"update", "note_foreign", "estop_frame", "release_estops", "take_readings"}
ALLOWED = {  # the modules that may call the table's writers, and which
    "onboard/busio.py": WRITERS - {"take_readings"},
    "toolchain/onboard_eval.py": {"take_readings"},
}


def _on_table(node: ast.AST, names: bool) -> bool:
    """Whether an expression goes through an attribute ``table`` (``self.table.x[m]``) or,
    where ``names`` (a module that knows ``SensorTable``), a variable ``table``."""
    while isinstance(node, ast.Attribute | ast.Subscript):
        if isinstance(node, ast.Attribute) and node.attr == "table":
            return True
        node = node.value
    return names and isinstance(node, ast.Name) and node.id == "table"


def violations(path: Path, rel: str) -> list[str]:
    out = []
    text = path.read_text()
    names = "SensorTable" in text
    for node in ast.walk(ast.parse(text)):
        targets = (
            node.targets if isinstance(node, ast.Assign)
            else [node.target] if isinstance(node, ast.AugAssign) else []
        )  # fmt: skip
        for t in targets:
            bind = isinstance(t, ast.Attribute) and t.attr == "table"  # self.table = ...
            if isinstance(t, ast.Attribute | ast.Subscript) and not bind and _on_table(t, names):
                out.append(f"{rel}:{node.lineno}: writes a table field")
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            if _on_table(f.value, names) and (f.attr in WRITERS or f.attr == "clear"):
                if f.attr not in ALLOWED.get(rel, set()):
                    out.append(f"{rel}:{node.lineno}: calls table {f.attr}")
    return sorted(out)


def test_only_the_bus_reader_writes_the_sensor_table():
    found = []
    for pkg in ("onboard", "sim", "toolchain", "calibration"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel != "onboard/sensing.py":  # the table itself
                found += violations(path, rel)
    assert found == [], found


def test_the_check_finds_a_second_writer(tmp_path):
    p = tmp_path / "m.py"
    p.write_text(
        "def f(self, table: SensorTable):\n    self.table.estops.clear()\n    table.gyro[0] = 1\n"
        "    self.table.update(d, t)\n    table.status += 1\n"
    )
    assert len(violations(p, "onboard/service.py")) == 4
    assert violations(p, "onboard/busio.py") == [
        "onboard/busio.py:2: calls table clear", "onboard/busio.py:3: writes a table field",
        "onboard/busio.py:5: writes a table field",
    ]  # fmt: skip
