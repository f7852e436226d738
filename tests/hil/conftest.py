import pytest

pytest.importorskip("dartpy")
