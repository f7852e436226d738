import subprocess
import sys

HEAVY = ("torch", "dartpy", "sklearn")


def test_onboard_import_is_light():
    code = (
        "import sys, onboard, onboard.robot\n"
        "import pkgutil, importlib\n"
        "for m in pkgutil.walk_packages(onboard.__path__, 'onboard.'):\n"
        "    importlib.import_module(m.name)\n"
        f"bad = [m for m in {HEAVY!r} if m in sys.modules]\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
