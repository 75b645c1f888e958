"""A fake of the depthai surface the oak backend uses, held to the installed wheel's stubs.

``stubs`` parses the ``.pyi`` stubs; ``checked`` holds fake classes to them; ``fake`` has the
fakes; ``bench`` the hardware they simulate and :func:`install`.
"""

from tests.depthai_fake.bench import FakeBoard, OakBench, install
from tests.depthai_fake.stubs import StubSurface, stub_surface

__all__ = ["FakeBoard", "OakBench", "StubSurface", "install", "stub_surface"]
