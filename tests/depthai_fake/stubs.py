"""The Python surface of the installed depthai wheel, read from its ``.pyi`` stubs with ``ast``.

pybind11 objects expose no ``inspect.signature``: the stubs the wheel ships are the one
machine-readable statement of what depthai accepts. :class:`StubSurface` parses them into
classes (methods with their overload signatures, attributes, enum members, nested classes,
bases) and module functions, and binds a call to a method's overloads.

pybind11-stubgen sometimes keeps one ``def`` of an overloaded method (``node.Camera.build``,
``ImgFrame.getTimestampDevice``) while the docstring it copies from pybind lists every
overload ("Overloaded function. 1. build(self: depthai.node.Camera, ...)"). A docstring's
signature lines are pybind's own, so they are used when present, the ``def`` otherwise.
"""

from __future__ import annotations

import ast
import datetime
import functools
import importlib.metadata
import importlib.util
import inspect
import numbers
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

STUB_FILES = {"": "__init__.pyi", "node": "node/__init__.pyi"}  # module -> file under depthai/

_POSITIONAL_ONLY = inspect.Parameter.POSITIONAL_ONLY
_POSITIONAL = inspect.Parameter.POSITIONAL_OR_KEYWORD
_VAR_POSITIONAL = inspect.Parameter.VAR_POSITIONAL
_KEYWORD_ONLY = inspect.Parameter.KEYWORD_ONLY
_VAR_KEYWORD = inspect.Parameter.VAR_KEYWORD
_UNNAMED = re.compile(r"arg\d+")  # pybind11 names an argument without py::arg "argN"
_PYBIND_REPR = re.compile(r"<[^<>]*>")  # a default pybind cannot print: <CameraBoardSocket.???: -1>
_NO_CONSTRUCTOR = "Initialize self."  # docstring of a pybind class that defines no __init__

# Which Python values pybind11's casters accept for a builtin annotation. An int caster takes
# anything with __index__ but not a float; a float caster takes ints; chrono takes a float.
_BUILTIN_CHECKS: dict[str, Callable[[object], bool]] = {
    "bool": lambda v: isinstance(v, bool | np.bool_),
    "int": lambda v: not isinstance(v, float) and hasattr(v, "__index__"),
    "float": lambda v: isinstance(v, numbers.Real),
    "str": lambda v: isinstance(v, str),
    "datetime.timedelta": lambda v: isinstance(v, datetime.timedelta | float),
}
_PRIMITIVES = (bool, int, float, str, bytes, type(None))


@dataclass(frozen=True)
class Param:
    """One parameter of a stub signature."""

    name: str
    kind: inspect._ParameterKind
    required: bool
    annotation: ast.expr | None


@dataclass(frozen=True)
class Signature:
    """One overload of a stub method or function, ``self`` left out."""

    text: str  # as the stub writes it, for messages
    params: tuple[Param, ...]

    def mismatch(
        self,
        args: tuple[object, ...],
        kwargs: dict[str, object],
        accepts: Callable[[object, ast.expr | None], bool],
    ) -> str | None:
        """Why ``args`` and ``kwargs`` do not bind to this overload; None when they do."""
        positional = [p for p in self.params if p.kind in (_POSITIONAL_ONLY, _POSITIONAL)]
        kinds = {p.kind for p in self.params}
        if len(args) > len(positional) and _VAR_POSITIONAL not in kinds:
            return f"takes {len(positional)} positional argument(s), {len(args)} given"
        bound = {p.name: (p, value) for p, value in zip(positional, args, strict=False)}
        by_name = {p.name: p for p in self.params if p.kind in (_POSITIONAL, _KEYWORD_ONLY)}
        for name, value in kwargs.items():
            if name in bound:
                return f"argument {name!r} given twice"
            if name not in by_name:
                if _VAR_KEYWORD in kinds:
                    continue
                return f"no keyword argument {name!r}"
            bound[name] = (by_name[name], value)
        missing = [p.name for p in self.params if p.required and p.name not in bound]
        if missing:
            return f"missing required argument(s) {', '.join(missing)}"
        for name, (param, value) in bound.items():
            if not accepts(value, param.annotation):
                expected = ast.unparse(param.annotation) if param.annotation else "?"
                return f"argument {name!r}={value!r} is not {expected}"
        return None


@dataclass
class StubClass:
    """One class of the stubs; ``key`` is its path under ``depthai`` ("node.Camera")."""

    key: str
    module: str  # "" (depthai) or "node" (depthai.node)
    bases: tuple[str, ...]  # as written: "Buffer", "depthai.DeviceNode", "RuntimeError"
    methods: dict[str, list[Signature]] = field(default_factory=dict)  # [] = not callable
    static: set[str] = field(default_factory=set)
    attributes: set[str] = field(default_factory=set)  # data, properties, class variables
    members: list[str] = field(default_factory=list)  # enum members in stub order
    nested: set[str] = field(default_factory=set)

    @property
    def is_enum(self) -> bool:
        """True for a pybind11 enum (it has ``__members__``)."""
        return "__members__" in self.attributes


class StubSurface:
    """The classes, functions and constants of the depthai stubs under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.version = importlib.metadata.version("depthai")
        self.classes: dict[str, StubClass] = {}
        self.functions: dict[str, list[Signature]] = {}  # "node.foo" or "foo"
        self.module_names: dict[str, set[str]] = {module: set() for module in STUB_FILES}
        self.unparsed: dict[str, list[str]] = {}  # "Class.method" -> signature lines not parsed
        for module, relative in STUB_FILES.items():
            tree = ast.parse((root / relative).read_text())
            self._read_module(tree.body, module)

    # -- parsing ---------------------------------------------------------------------------

    def _read_module(self, body: list[ast.stmt], module: str) -> None:
        names = self.module_names[module]
        for item in body:
            if isinstance(item, ast.ClassDef):
                names.add(item.name)
                self._read_class(item, module, module)
            elif isinstance(item, ast.FunctionDef):
                names.add(item.name)
                key = f"{module}.{item.name}" if module else item.name
                self.functions.setdefault(key, [])
                self._add_signatures(self.functions[key], item, key, static=True)
            elif isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                names.add(item.target.id)
            elif isinstance(item, ast.Assign):
                names.update(t.id for t in item.targets if isinstance(t, ast.Name))
            elif isinstance(item, ast.ImportFrom) and (
                item.level or (item.module or "").startswith("depthai")  # import node as node
            ):
                names.update(alias.asname or alias.name for alias in item.names)

    def _read_class(self, node: ast.ClassDef, module: str, outer: str) -> None:
        key = f"{outer}.{node.name}" if outer else node.name
        stub = StubClass(key, module, tuple(ast.unparse(base) for base in node.bases))
        self.classes[key] = stub
        written = key.removeprefix(f"{module}.") if module else key  # how the file names it
        for item in node.body:
            if isinstance(item, ast.ClassDef):
                stub.nested.add(item.name)
                self._read_class(item, module, key)
            elif isinstance(item, ast.FunctionDef):
                decorators = [ast.unparse(d) for d in item.decorator_list]
                if "property" in decorators or any(d.endswith(".setter") for d in decorators):
                    stub.attributes.add(item.name)
                    continue
                static = "staticmethod" in decorators
                if static:
                    stub.static.add(item.name)
                signatures = stub.methods.setdefault(item.name, [])
                self._add_signatures(signatures, item, f"{key}.{item.name}", static)
            elif isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                name = item.target.id
                stub.attributes.add(name)
                if not name.startswith("__") and ast.unparse(item.annotation) == (
                    f"ClassVar[{written}]"
                ):
                    stub.members.append(name)
            elif isinstance(item, ast.Assign):
                stub.attributes.update(t.id for t in item.targets if isinstance(t, ast.Name))

    def _add_signatures(
        self, into: list[Signature], node: ast.FunctionDef, where: str, static: bool
    ) -> None:
        """Add a def's overloads (its docstring's signatures, else the def) to ``into``."""
        doc = ast.get_docstring(node) or ""
        generic = not node.args.args[1:] and node.args.vararg and node.args.kwarg
        if generic and doc.startswith(_NO_CONSTRUCTOR):
            return  # pybind defines no constructor: calling it raises TypeError
        signatures = self._docstring_signatures(doc, node.name, where)
        if not signatures:
            text = f"{node.name}({ast.unparse(node.args)})"
            signatures = [_signature(node.args, text, static)]
        for signature in signatures:
            if signature.text not in {s.text for s in into}:
                into.append(signature)

    def _docstring_signatures(self, doc: str, name: str, where: str) -> list[Signature]:
        if "Overloaded function." in doc:
            pattern = re.compile(rf"\s*\d+\.\s+({name}\(.*)")
            lines = [m.group(1) for line in doc.splitlines() if (m := pattern.fullmatch(line))]
        else:
            first = doc.splitlines()[0] if doc else ""
            lines = [first] if first.startswith(f"{name}(") else []
        signatures = []
        for line in lines:
            params = _parenthesized(line[len(name) :]).replace("::", ".")  # dai::Calibration...
            while _PYBIND_REPR.search(params):
                params = _PYBIND_REPR.sub("...", params)
            try:
                parsed = ast.parse(f"def f({params}): pass").body[0]
            except SyntaxError:
                self.unparsed.setdefault(where, []).append(line)
                continue
            assert isinstance(parsed, ast.FunctionDef)
            static = not (parsed.args.args and parsed.args.args[0].arg == "self")
            signatures.append(_signature(parsed.args, line, static))
        return signatures

    # -- lookups ---------------------------------------------------------------------------

    def stub_file(self, key: str) -> Path:
        """The stub file declaring the class (or module, "" / "node") ``key``."""
        module = self.classes[key].module if key in self.classes else key
        return self.root / STUB_FILES[module]

    def resolve(self, written: str, module: str) -> str | None:
        """The class key a stub annotation or base names ("depthai.node.Camera", "Buffer")."""
        name = written.removeprefix("depthai.")
        candidates = [name] if written.startswith("depthai.") or not module else []
        if not candidates:
            candidates = [f"{module}.{name}", name]
        return next((c for c in candidates if c in self.classes), None)

    def mro(self, key: str) -> list[StubClass]:
        """The class and its stub bases, depth first (the stubs' chains are single)."""
        result: list[StubClass] = []
        todo = [key]
        while todo:
            stub = self.classes.get(todo.pop(0))
            if stub is None or stub in result:
                continue
            result.append(stub)
            bases = [self.resolve(base, stub.module) for base in stub.bases]
            todo[0:0] = [base for base in bases if base]
        return result

    def find(self, key: str, name: str) -> tuple[str, StubClass] | None:
        """("method" | "class" | "attribute", declaring class) of ``key.name``, or None."""
        for stub in self.mro(key):
            if name in stub.methods:
                return "method", stub
            if name in stub.nested:
                return "class", stub
            if name in stub.attributes:
                return "attribute", stub
        return None

    def has_path(self, path: str) -> bool:
        """Whether a dotted path under depthai ("ImgFrame.Type.NV12") is in the stubs."""
        key, parts = "", path.split(".")
        for index, part in enumerate(parts):
            last = index == len(parts) - 1
            if key in self.module_names:  # a module: "" or "node"
                child = f"{key}.{part}" if key else part
                if child in self.classes or child in self.module_names:
                    key = child
                    continue
                return last and part in self.module_names[key]
            found = self.find(key, part)
            if found is None:
                return False
            if found[0] == "class":
                key = f"{found[1].key}.{part}"
            elif not last:
                return False
        return True

    def missing(self, key: str, name: str) -> str:
        """AttributeError text for ``depthai.<key>.<name>`` (a class or module key)."""
        where = f"depthai.{key}" if key else "depthai"
        if key in self.module_names:
            known = name in self.module_names[key]
        else:
            known = self.find(key, name) is not None
        if known:
            return (
                f"{where}.{name} is in the depthai {self.version} stubs but the fake does not "
                "implement it: add it to tests/depthai_fake/fake.py"
            )
        return (
            f"{where} has no attribute {name!r} in the depthai {self.version} stubs "
            f"({self.stub_file(key)})"
        )

    # -- calls -----------------------------------------------------------------------------

    def check_call(
        self,
        key: str,
        name: str,
        args: tuple[object, ...],
        kwargs: dict[str, object],
        stub_key_of: Callable[[object], str | None],
    ) -> None:
        """Raise TypeError naming the stub when no overload of ``key.name`` takes the call.

        ``stub_key_of`` gives the stub class of a fake object (None for other values), so an
        argument annotated with a depthai class must be a fake of that class or a subclass.
        """
        found = self.find(key, name)
        where = f"depthai.{key}.{name}"
        if found is None or found[0] != "method":
            raise TypeError(f"{where} is not a method in the depthai {self.version} stubs")
        owner = found[1]
        if owner.key != key:
            where += f" (declared on depthai.{owner.key})"
        signatures = owner.methods[name]
        if not signatures:
            raise TypeError(f"{where}: the stubs give no signature (pybind defines none)")

        def accepts(value: object, annotation: ast.expr | None) -> bool:
            return self._accepts(value, annotation, owner.module, stub_key_of)

        reasons = []
        for signature in signatures:
            reason = signature.mismatch(args, kwargs, accepts)
            if reason is None:
                return
            reasons.append(f"  {signature.text}: {reason}")
        call = ", ".join([*map(repr, args), *(f"{k}={v!r}" for k, v in kwargs.items())])
        raise TypeError(
            f"{where}({call}) matches no overload in the depthai {self.version} stubs "
            f"({self.stub_file(owner.key)}):\n" + "\n".join(reasons)
        )

    def _accepts(
        self,
        value: object,
        annotation: ast.expr | None,
        module: str,
        stub_key_of: Callable[[object], str | None],
    ) -> bool:
        """Whether pybind11 would take ``value`` for ``annotation`` (unknown types: yes)."""
        if annotation is None:
            return True
        if isinstance(annotation, ast.Constant):
            return annotation.value is not None or value is None
        if isinstance(annotation, ast.BinOp) and isinstance(annotation.op, ast.BitOr):
            return any(
                self._accepts(value, side, module, stub_key_of)
                for side in (annotation.left, annotation.right)
            )
        if isinstance(annotation, ast.Subscript):
            return self._accepts_generic(value, annotation, module, stub_key_of)
        written = ast.unparse(annotation)
        if written in _BUILTIN_CHECKS:
            return _BUILTIN_CHECKS[written](value)
        key = self.resolve(written, module)
        if key is None:
            return True  # numpy.ndarray, os.PathLike, a TypeVar: not checked
        value_key = stub_key_of(value)
        if value_key is None:
            return not isinstance(value, _PRIMITIVES)  # other objects may convert
        return key in {stub.key for stub in self.mro(value_key)}

    def _accepts_generic(
        self,
        value: object,
        annotation: ast.Subscript,
        module: str,
        stub_key_of: Callable[[object], str | None],
    ) -> bool:
        head = ast.unparse(annotation.value).removeprefix("typing.")
        inner = annotation.slice
        items = list(inner.elts) if isinstance(inner, ast.Tuple) else [inner]

        def accepts(v: object, item: ast.expr) -> bool:
            return self._accepts(v, item, module, stub_key_of)

        if head == "Optional":
            return value is None or accepts(value, items[0])
        if head == "Union":
            return any(accepts(value, item) for item in items)
        if head in ("tuple", "list"):
            if not isinstance(value, tuple | list):
                return False  # pybind11 casts a sequence, never a str or a scalar
            if head == "list" or ast.unparse(items[-1]) == "...":
                return all(accepts(v, items[0]) for v in value)
            return len(value) == len(items) and all(map(accepts, value, items))
        return True  # dict[...], Callable[...], Type[T]: not checked


def _parenthesized(text: str) -> str:
    """The text inside the parentheses that open ``text`` (quotes and nesting respected)."""
    depth, quote = 0, ""
    for index, char in enumerate(text):
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in "([{":
            depth += 1
        elif char in ")]}":
            depth -= 1
            if depth == 0:
                return text[1:index]
    raise ValueError(f"unbalanced signature: {text}")


def _signature(args: ast.arguments, text: str, static: bool) -> Signature:
    """A Signature from parsed arguments; ``self`` dropped unless static."""
    positional = [*args.posonlyargs, *args.args]
    first_default = len(positional) - len(args.defaults)
    params = []
    for index, arg in enumerate(positional):
        if index == 0 and not static:
            continue
        unnamed = arg in args.posonlyargs or _UNNAMED.fullmatch(arg.arg)
        kind = _POSITIONAL_ONLY if unnamed else _POSITIONAL
        params.append(Param(arg.arg, kind, index < first_default, arg.annotation))
    if args.vararg:
        params.append(Param(args.vararg.arg, _VAR_POSITIONAL, False, None))
    for arg, default in zip(args.kwonlyargs, args.kw_defaults, strict=True):
        params.append(Param(arg.arg, _KEYWORD_ONLY, default is None, arg.annotation))
    if args.kwarg:
        params.append(Param(args.kwarg.arg, _VAR_KEYWORD, False, None))
    return Signature(text, tuple(params))


def stub_root() -> Path:
    """The directory of the installed wheel's stubs (found without importing depthai)."""
    spec = importlib.util.find_spec("depthai")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError("depthai is not installed")
    return Path(spec.origin).parent / "depthai"


@functools.cache
def stub_surface() -> StubSurface:
    """The installed wheel's stubs, parsed once per test session (0.4 s)."""
    return StubSurface(stub_root())
