"""Fake classes held to the depthai stubs: the base class, generated enums, the fake module.

A fake class is declared with depthai's name and its stub path (``class Camera(Fake,
stub="node.Camera")``). When the class is created, everything it defines must exist in the
stubs as the same kind (method, static method, attribute or property, nested class); each
method and the constructor then bind every call to the stub's overloads first, raising
TypeError that names the stub. Reading an attribute the fake lacks raises AttributeError
saying whether the stubs have it, and so does setting a public attribute the stubs lack.
An enum is generated from the stubs with all its members (values are the stub order: the
stubs give none). Fakes build their own objects with ``_new``, which skips the checks.
"""

from __future__ import annotations

import functools
import inspect
import types
from collections.abc import Callable
from typing import Any, ClassVar

from tests.depthai_fake.stubs import StubSurface, stub_surface

# Names Python itself puts in a class body, not part of the depthai surface.
_PYTHON_NAMES = {
    "__module__", "__qualname__", "__doc__", "__dict__", "__weakref__", "__annotations__",
    "__classcell__", "__firstlineno__", "__static_attributes__", "__init_subclass__",
    "__getattr__", "__setattr__", "__repr__", "__orig_bases__", "__parameters__",
}  # fmt: skip


def _no_fault(call: str) -> None:
    return None


# Runs before each checked call with its stub name ("Pipeline.stop"): the installed bench's
# ``before``, which raises the errors a test injected.
_fault_hook: Callable[[str], None] = _no_fault


def stub_key_of(value: object) -> str | None:
    """The stub class of a fake object (None for anything else)."""
    return type(value)._stub if isinstance(value, Fake) else None


class _StubMeta(type):
    """Metaclass of the fakes: construction is checked, class attributes come from the stubs."""

    _stub: str

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        stub_surface().check_call(cls._stub, "__init__", args, kwargs, stub_key_of)
        _fault_hook(f"{cls._stub}.__init__")
        return super().__call__(*args, **kwargs)

    def __getattr__(cls, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        key = f"{cls._stub}.{name}"
        surface = stub_surface()
        if key in surface.classes and surface.classes[key].is_enum:
            enum = enum_class(key)
            type.__setattr__(cls, name, enum)
            return enum
        raise AttributeError(surface.missing(cls._stub, name))


class Fake(metaclass=_StubMeta):
    """Base of the fake depthai classes (see the module docstring)."""

    _stub: ClassVar[str] = ""

    def __init_subclass__(cls, stub: str = "", **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls._stub = stub
        if stub:
            _check_against_stubs(cls, stub_surface())

    @classmethod
    def _new(cls, **state: Any) -> Any:
        """An instance built by the fake itself: no constructor check; public names checked."""
        obj = object.__new__(cls)
        for name, value in state.items():
            setattr(obj, name, value)
        return obj

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        raise AttributeError(stub_surface().missing(type(self)._stub, name))

    def __setattr__(self, name: str, value: Any) -> None:
        if not name.startswith("_"):
            found = stub_surface().find(type(self)._stub, name)
            if found is None or found[0] != "attribute":
                raise AttributeError(
                    f"depthai.{type(self)._stub}.{name} is not an attribute in the stubs"
                )
        object.__setattr__(self, name, value)


def _check_against_stubs(cls: type[Fake], surface: StubSurface) -> None:
    """Refuse a fake member the stubs lack (or have as another kind); wrap its methods."""
    for name, value in list(vars(cls).items()):
        if name in _PYTHON_NAMES or (name.startswith("_") and not name.endswith("__")):
            continue
        found = surface.find(cls._stub, name)
        kind = found[0] if found else None
        if isinstance(value, staticmethod) or inspect.isfunction(value):
            wanted = "method"
        elif isinstance(value, type):
            wanted = "class" if kind == "class" else "attribute"  # QueueException: a ClassVar
        else:
            wanted = "attribute"  # a property or a value
        if kind != wanted:
            raise TypeError(
                f"fake depthai.{cls._stub}.{name} is a {wanted} but the depthai "
                f"{surface.version} stubs have {'it as a ' + kind if kind else 'no such name'}"
            )
        if wanted != "method":
            continue
        assert found is not None
        static = isinstance(value, staticmethod)
        if static != (name in found[1].static):
            raise TypeError(f"fake depthai.{cls._stub}.{name}: static differs from the stubs")
        unparsed = surface.unparsed.get(f"{found[1].key}.{name}")
        if unparsed:
            raise TypeError(f"depthai.{cls._stub}.{name}: stub signatures not parsed: {unparsed}")
        if name != "__init__":  # the constructor is checked by the metaclass
            setattr(cls, name, _checked_method(cls._stub, name, value))


def _checked_method(stub: str, name: str, value: Callable | staticmethod) -> Any:
    static = isinstance(value, staticmethod)
    function = value.__func__ if isinstance(value, staticmethod) else value

    @functools.wraps(function)
    def call(*args: Any, **kwargs: Any) -> Any:
        stub_surface().check_call(stub, name, args if static else args[1:], kwargs, stub_key_of)
        _fault_hook(f"{stub}.{name}")
        return function(*args, **kwargs)

    return staticmethod(call) if static else call


class FakeEnum(Fake):
    """A member of a depthai enum: ``name``, ``value``, equality and hashing like pybind's."""

    @property
    def name(self) -> str:
        """The member's name."""
        return self._name

    @property
    def value(self) -> int:
        """Its position in the stub (the stubs give no values)."""
        return self._value

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other._name == self._name  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash((type(self)._stub, self._name))

    def __index__(self) -> int:
        return self._value

    def __repr__(self) -> str:
        return f"<{type(self)._stub}.{self._name}: {self._value}>"


@functools.cache
def enum_class(key: str) -> type[FakeEnum]:
    """The fake of the stub enum ``key`` ("CameraBoardSocket", "ImgFrame.Type")."""
    stub = stub_surface().classes[key]
    if not stub.is_enum:
        raise TypeError(f"depthai.{key} is not an enum in the stubs")
    cls = _StubMeta(key.rsplit(".", 1)[-1], (FakeEnum,), {"__qualname__": key}, stub=key)
    for value, member in enumerate(stub.members):
        type.__setattr__(cls, member, cls._new(_name=member, _value=value))
    return cls


def enum_member(key: str, name: str) -> FakeEnum:
    """A member of a stub enum, refused like an attribute read when the stubs lack it."""
    return getattr(enum_class(key), name)


def check_exception(cls: type[BaseException], key: str) -> None:
    """Refuse a fake exception whose stub class is missing or has other bases."""
    stub = stub_surface().classes.get(key)
    bases = [base.__name__ for base in cls.__bases__]
    if stub is None or [b.removeprefix("depthai.") for b in stub.bases] != bases:
        raise TypeError(f"fake depthai.{key}{tuple(bases)} differs from the stubs: {stub}")


class FakeModule(types.ModuleType):
    """``depthai`` or ``depthai.node``: the fakes given, stub enums on demand, else refused."""

    def __init__(self, name: str, key: str, members: dict[str, object]) -> None:
        super().__init__(name)
        self._key = key
        surface = stub_surface()
        for attribute, value in members.items():
            if attribute not in surface.module_names[key]:
                raise TypeError(f"{name}.{attribute} is not in the depthai stubs")
            setattr(self, attribute, value)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        key = f"{self._key}.{name}" if self._key else name
        surface = stub_surface()
        if key in surface.classes and surface.classes[key].is_enum:
            enum = enum_class(key)
            setattr(self, name, enum)
            return enum
        raise AttributeError(surface.missing(self._key, name))
