"""Modelica source -> pymoca CasADi model, plus the metadata pymoca drops.

pymoca 0.12 with CasADi 3.8 needs two small shims (see `_install_pymoca_shims`).
pymoca's CasADi model carries no units or descriptions and ignores
``annotation(experiment(...))``; we read those from pymoca's own flattened AST
and from the source text.

Errors in the Modelica source (syntax, unsupported constructs, an unknown
model) surface as `ModelicaError`, which names the file and, where the parser
knows it, the line.
"""
from __future__ import annotations

import contextlib
import io
import re
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

MODELICA_DIR = Path(__file__).resolve().parent.parent / "modelica"


class ModelicaError(RuntimeError):
    """A Modelica model could not be read; the message names file and line."""


def _install_pymoca_shims() -> None:
    """Make pymoca 0.12 work with CasADi 3.8.

    - pymoca maps '/' to MX.__div__, which CasADi 3.8 no longer defines.
    - Functions inside a package get names like 'Pkg.f', which CasADi rejects
      as Function names; we sanitise them to 'Pkg_f'.
    """
    from pymoca.backends.casadi import generator

    if not hasattr(ca.MX, "__div__"):
        ca.MX.__div__ = ca.MX.__truediv__
    if getattr(generator.Generator.get_function, "_sanitised", False):
        return
    original = generator.Generator.get_function

    def get_function(self, function_name):
        cls = self.root.classes.get(function_name)
        if cls is not None:
            cls.name = re.sub(r"[^A-Za-z0-9]+", "_", cls.name)
        return original(self, function_name)

    get_function._sanitised = True
    generator.Generator.get_function = get_function


@dataclass(frozen=True)
class SymbolInfo:
    """What the flattened Modelica says about one (scalar or array) symbol."""

    name: str
    unit: str | None
    description: str
    prefixes: tuple[str, ...]


SHIPPED_PACKAGE = "LWRPitch"


def library_dirs(modelica_dir: Path = MODELICA_DIR) -> list[Path]:
    """The folders read for a model of `modelica_dir`: that folder, then the project's modelica/ as a library (as a
    Modelica tool's MODELICAPATH), so that a package of the user's own can use the shipped building blocks
    (`extends LWRPitch.PlanarChain`, `LWRPitch.ElasticJoint wrist`); not when the folder is modelica/ or holds an
    LWRPitch of its own (a copy), which would define its classes twice."""
    d = Path(modelica_dir)
    own = d.resolve() == MODELICA_DIR.resolve() or (d / SHIPPED_PACKAGE).exists() or (d / f"{SHIPPED_PACKAGE}.mo").exists()
    return [d] if own else [d, MODELICA_DIR]


def source_files(modelica_dir: Path = MODELICA_DIR) -> list[Path]:
    """The .mo files of the classes in `modelica_dir` and in its libraries (`library_dirs`), folder by folder, as a
    Modelica tool reads a MODELICAPATH entry: its own .mo files and its package folders (those with a package.mo),
    each with its sub-packages. Why not every .mo below it: a folder that holds other things (`--modelica-dir
    /tmp`) had every stray .mo file under it read, and the first broken one, in another project's folder, failed
    the model."""
    return [p for d in library_dirs(modelica_dir) for p in sorted(_package_files(Path(d)))]


def _package_files(folder: Path) -> list[Path]:
    """The .mo files directly in `folder`, and those of its sub-folders that are packages (hold a package.mo)."""
    out = [p for p in folder.glob("*.mo") if p.is_file()]      # a folder named X.mo is no source file
    for sub in folder.iterdir():
        if _is_package(sub):
            out += _package_files(sub)
    return out


def _is_package(path: Path) -> bool:
    """Whether `path` is a package folder (holds a package.mo); a folder this process may not read is not one (a
    --modelica-dir such as /tmp holds other users' folders)."""
    try:
        return path.is_dir() and (path / "package.mo").is_file()
    except OSError:
        return False


def read_source(path: Path) -> str:
    """The text of a .mo file, or a ModelicaError naming the file and the first byte that is not UTF-8 (Modelica
    sources are UTF-8 text, MLS 3.x section 13.4; a file saved as Latin-1 had ended in a UnicodeDecodeError
    traceback)."""
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise ModelicaError(f"{path}:{line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}): "
                            "Modelica files are UTF-8; save the file as UTF-8") from None


def _folders_without_package(modelica_dir: Path) -> list[Path]:
    """Sub-folders of `modelica_dir` that hold .mo files but no package.mo (not read: `source_files`)."""
    d = Path(modelica_dir)
    if not d.is_dir():
        return []
    return sorted(sub for sub in d.iterdir() if sub.is_dir() and not _is_package(sub) and any(sub.glob("*.mo")))


def _parse_all(modelica_dir: Path):
    from pymoca import parser

    root = None
    for order in package_orders(modelica_dir):
        _check_package_order(order)
    for path in source_files(modelica_dir):
        text = read_source(path)
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                parsed = parser.parse(text)
        except Exception as exc:  # antlr or pymoca tree errors
            m = re.search(r"line (\d+)(?::(\d+))?", str(exc))
            where = f"{path}:{m.group(1)}:{m.group(2) or 0}" if m else str(path)
            raise ModelicaError(f"{where}: Modelica syntax error: {exc}") from None
        if parsed is None or err.getvalue().strip():
            # ANTLR prints 'line L:C message' for syntax errors and recovers.
            msg = err.getvalue().strip().splitlines()
            loc = msg[0] if msg else "unknown position"
            m = re.match(r"line (\d+):(\d+) (.*)", loc)
            where = f"{path}:{m.group(1)}:{m.group(2)}" if m else str(path)
            detail = m.group(3) if m else loc
            raise ModelicaError(f"{where}: Modelica syntax error: {detail}")
        _check_class_structure(parsed, path, text)
        _check_functions(parsed, path, text)
        root = parsed if root is None else (root.extend(parsed) or root)
    if root is None:
        raise ModelicaError(f"{modelica_dir}: no .mo files found")
    return root


def _code_only(text: str) -> str:
    """`text` with its strings and comments (multi-line ones too) blanked, its line numbers kept."""
    blank = lambda m: "\n" * m.group(0).count("\n")  # noqa: E731
    return re.sub(r'"(?:[^"\\]|\\.)*"|/\*.*?\*/|//[^\n]*', blank, text, flags=re.S)


_CLASS_OPEN = re.compile(r"\b(model|package|block|function|record|class|connector|type)\s+(extends\s+)?([A-Za-z_]\w*)"
                         r"(\s*=)?")
_CLASS_END = re.compile(r"\bend\s+([A-Za-z_]\w*)\s*;")


def package_orders(modelica_dir: Path = MODELICA_DIR) -> list[Path]:
    """The package.order files of the package folders that `source_files` reads (the order in which a Modelica
    tool lists a package's classes; `_check_package_order`)."""
    return sorted({p.parent / "package.order" for p in source_files(modelica_dir)
                   if p.name == "package.mo" and (p.parent / "package.order").is_file()})


def _check_package_order(order: Path) -> None:
    """ModelicaError for a name in `order` that its package does not define: no <name>.mo, no <name>/ package
    folder, and no class or constant of that name in its package.mo (MLS 3.x section 13.4.2.2). The MLS
    leaves such an order to the tool (a warning may be given); the pipeline refuses it, since a stale line is most
    likely a class deleted or renamed by mistake, and pymoca does not read package.order at all (it had gone on in
    silence)."""
    pkg = order.parent
    code = _code_only(read_source(pkg / "package.mo"))
    declared = ({m.group(3) for m in _CLASS_OPEN.finditer(code)}
                | set(re.findall(r"\bconstant\s+[A-Za-z_][\w.]*(?:\s*\[[^\]]*\])?\s+([A-Za-z_]\w*)", code)))
    for i, line in enumerate(read_source(order).splitlines(), 1):
        name = line.strip().lstrip("\ufeff").strip()      # a byte-order mark is whitespace there (MLS 13.4.2.2)
        if name and not ((pkg / f"{name}.mo").is_file() or _is_package(pkg / name) or name in declared):
            raise ModelicaError(f"{order}:{i}: package {pkg.name} lists '{name}', which it does not define (no "
                                f"{name}.mo, no {name}/package.mo, no class or constant {name} in its package.mo): "
                                "remove the line or add the class")


def _check_class_structure(tree, path: Path, text: str) -> None:
    """Refuse what pymoca 0.12's parser accepts without a word: a class closed by another name (`model M ...
    end N;`, an error in Modelica and in every other tool), an `end N;` after the last class, and a file whose
    classes it did not read at all (a first line `withinQ;` made it drop the whole file). A class never closed
    is the parser's own syntax error. Checked on the code alone (strings and comments blanked)."""
    code = _code_only(text)
    line = lambda pos: code.count("\n", 0, pos) + 1  # noqa: E731
    events = sorted([(m.start(), "open", m) for m in _CLASS_OPEN.finditer(code) if not m.group(4)]
                    + [(m.start(), "end", m) for m in _CLASS_END.finditer(code)
                       if m.group(1) not in ("if", "for", "when", "while")])
    stack, top = [], []
    for pos, kind, m in events:
        if kind == "open":
            if m.group(1) == "function" and code[max(0, m.start() - 80):m.start()].rstrip().endswith(("(", ",")):
                continue        # a function argument (`function f(x = 1)`), not a definition
            stack.append((m.group(3), m.group(1), line(pos)))
            if len(stack) == 1:
                top.append(stack[0])
            continue
        if not stack:
            raise ModelicaError(f"{path}:{line(pos)}: 'end {m.group(1)};' closes no class")
        name, what, opened = stack.pop()
        if m.group(1) != name:
            raise ModelicaError(f"{path}:{line(pos)}: 'end {m.group(1)};' closes {what} {name} (opened at line "
                                f"{opened}): a class must end with its own name")
    read = {c.name for c in _iter_classes(tree)}     # a `within P;` file's classes are nested in P's
    for name, what, opened in top:
        if name not in read:
            first = next((i for i, ln in enumerate(code.splitlines(), 1) if ln.strip()), 1)
            raise ModelicaError(f"{path}:{first}: Modelica syntax error: the parser read no {what} {name} (line "
                                f"{opened}) from this file: a syntax error before it, from line {first} on")


def _iter_classes(cls):
    for sub in cls.classes.values():
        yield sub
        yield from _iter_classes(sub)


def _line_of(text: str, pattern: str, after: str) -> int:
    start = text.find(after)
    m = re.compile(pattern, re.M).search(text, max(start, 0))
    return text.count("\n", 0, m.start()) + 1 if m else 0


def _has_array(node) -> bool:
    from pymoca import ast

    if isinstance(node, ast.Array):
        return True
    if isinstance(node, (list, tuple)):
        return any(_has_array(n) for n in node)
    if isinstance(node, ast.Node):
        return any(_has_array(v) for v in vars(node).values())
    return False


# the when-clause (keywords) and the event operators as calls; not sample/change, which may name a variable
_EVENTS = re.compile(r"\b(?:(when|elsewhen)\b|(reinit|pre|edge)\s*\(|(initial|terminal)\s*\(\s*\))")


def _raise_if_events(modelica_dir: Path, model_name: str) -> None:
    """When pymoca failed to translate a model on an event ('Tried to look up expression before it was reached by
    the tree walker'): ModelicaError at the first `when`, `reinit(`, `pre(`, `edge(`, `initial()`, `terminal()` of
    the package's sources (the model's own file first), if there is one. Events are valid Modelica, but the
    pipeline plans and exports a smooth ODE (the FMUs declare no event indicators). Only after that failure:
    another model of the package (a test bench) may have events that the model translated does not use.
    `initial equation` (a section, no call) is not an event. On the code alone (strings, comments blanked)."""
    own = model_file(model_name, modelica_dir)
    for path in sorted(source_files(modelica_dir), key=lambda f: f != own):
        code = _code_only(read_source(path))
        for m in _EVENTS.finditer(code):
            word = next(g for g in m.groups() if g)
            line = code.count("\n", 0, m.start()) + 1
            raise ModelicaError(f"{path}:{line}: pymoca cannot translate '{model_name}', and '{word}' here is an "
                                "event (a when-clause or an event operator), which the pipeline does not support: "
                                "the plant must be a smooth ODE (its FMUs declare no event indicators); write a "
                                "discontinuity as a smooth function (e.g. tanh) instead") from None


def _check_functions(tree, path: Path, text: str) -> None:
    """Refuse function bodies that pymoca 0.12 translates wrongly without a word.

    pymoca handles functions made of scalar assignments only; a for/while
    loop, an indexed assignment or an array constructor in a function gives a
    silently wrong CasADi function, so they are errors here.
    """
    from pymoca import ast

    for cls in _iter_classes(tree):
        if cls.type != "function":
            continue
        for st in cls.statements:
            what = None
            if isinstance(st, (ast.ForStatement, ast.WhileStatement)):
                what, pat = "a for/while loop", r"^\s*(for|while)\b"
            elif isinstance(st, ast.AssignmentStatement) and any(
                getattr(ref, "indices", None) and any(i != [None] for i in ref.indices) for ref in st.left
            ):
                what, pat = "an indexed assignment", r"\]\s*:="
            elif isinstance(st, ast.AssignmentStatement) and _has_array(st.right):
                what, pat = "an array constructor", r"\{"
            if what:
                line = _line_of(text, pat, f"function {cls.name}")
                raise ModelicaError(
                    f"{path}:{line}: function {cls.name} uses {what}, which pymoca 0.12 does not translate "
                    "correctly; write the function with scalar assignments only"
                )


def library_model_note(model_name: str, modelica_dir: Path, named_by: str | None = None) -> str | None:
    """A warning when `model_name` is not defined in `modelica_dir` but in the project's modelica/, the library read
    after it (`library_dirs`): a --modelica-dir one level too high or too low, or without the package, would otherwise
    plan, export or co-simulate the shipped model without a word. None when the folder is modelica/ itself, defines
    the model, or defines no model of that name at all (then loading the model fails and says so). `named_by` says
    where the model's name came from (a config's [plant] model): the folder may hold another model that the user
    meant, which is named there."""
    d = Path(modelica_dir)
    parts = model_name.split(".")
    top = parts[0]
    try:
        if not d.is_dir() or d.resolve() == MODELICA_DIR.resolve():
            return None
        path = model_file(model_name, d)
        # the library's file of exactly this name (model_file also finds a class of that last name elsewhere), and
        # not one reached through the given folder (a link to the library's package there is the folder's own)
        if path.is_relative_to(d) or path.resolve() != MODELICA_DIR.resolve().joinpath(*parts[:-1], parts[-1] + ".mo"):
            return None
        below = sorted(f"{sub.name}/{pkg.name}" for sub in d.iterdir() if sub.is_dir() and not _is_package(sub)
                       for pkg in _subfolders(sub) if pkg.name == top and _is_package(pkg))
    except (OSError, ModelicaError):
        return None
    hint = (f"; one folder down there is {', '.join(below[:3])}: give --modelica-dir the folder that holds the "
            "package") if below else f"; a package of your own is a folder {top}/ with a package.mo in it" + (
        f", and a model of yours of another name is named in {named_by}" if named_by else "")
    return (f"--modelica-dir {d} defines no {model_name}, so the project's is used ({path}, the library read after "
            f"that folder){hint}")


def _subfolders(folder: Path) -> list[Path]:
    try:
        return [p for p in folder.iterdir() if p.is_dir()]
    except OSError:
        return []


def model_file(model_name: str, modelica_dir: Path = MODELICA_DIR) -> Path:
    """File that defines `model_name` (package directory layout, one class per file)."""
    if not re.fullmatch(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*", model_name or ""):
        # '' had been looked up as a class and reported as "a model  is defined in ...ElasticJoint.mo"
        raise ModelicaError(f"{modelica_dir}: {model_name!r} is not a Modelica class name (a dotted name such as "
                            "'LWRPitch.LWR4PlusPitch')")
    parts = model_name.split(".")
    candidate = Path(modelica_dir).joinpath(*parts[:-1], parts[-1] + ".mo")
    files = source_files(modelica_dir)
    if candidate in files:      # not one in a folder without a package.mo, which is not read
        return candidate
    for path in files:
        if re.search(rf"\bmodel\s+{re.escape(parts[-1])}\b", read_source(path)):
            # the name the file's place gives the class (a package's file, or its package.mo holding it)
            folder = next(d for d in library_dirs(modelica_dir) if path.is_relative_to(d))
            within = list(path.relative_to(folder).with_suffix("").parts)
            if within[-1] in ("package", parts[-1]):
                within = within[:-1]
            qualified = ".".join(within + [parts[-1]])
            if len(parts) == 1 and qualified != model_name:
                # a name without its package (pymoca failed on it with a message about unsupported constructs);
                # a dotted name may name a class nested in a file's packages, which the file's place does not show
                raise ModelicaError(f"{modelica_dir}: there is no class '{model_name}'; a model {parts[-1]} is "
                                    f"defined in {path}: its full name is '{qualified}'")
            return path
    unread = _folders_without_package(modelica_dir)
    hint = (f" ({', '.join(f'{u.name}/' for u in unread[:3])} hold{'s' if len(unread) == 1 else ''} .mo files but no "
            "package.mo, so they were not read: a Modelica package folder needs one)") if unread else ""
    import difflib

    package = Path(modelica_dir) / parts[0]
    if (package / "package.mo").is_file():      # the package is there: a typo of one of its classes?
        names = sorted(".".join((parts[0], *f.relative_to(package).with_suffix("").parts)) for f in files
                       if f.is_relative_to(package) and f.name != "package.mo")
        close = difflib.get_close_matches(model_name, names, 3, 0.8)
        if close:
            hint += f"; classes of a close name there: {', '.join(close)}"
    elif Path(modelica_dir).resolve() == MODELICA_DIR.resolve():    # --modelica-dir forgotten, most likely
        hint += (f"; a model of a package of your own ({parts[0]}) is read from the folder that holds the package: "
                 "give it as --modelica-dir (make: MODELICA_DIR=)")
    raise ModelicaError(f"{modelica_dir}: model '{model_name}' is not defined in any .mo file{hint}")


def read_symbols(model_name: str, modelica_dir: Path = MODELICA_DIR) -> dict[str, SymbolInfo]:
    """Units, descriptions and prefixes of every symbol of the flattened model."""
    from pymoca import ast, tree

    _install_pymoca_shims()
    root = _parse_all(modelica_dir)
    try:
        flat = tree.flatten(root, ast.ComponentRef.from_string(model_name))
    except Exception as exc:
        raise ModelicaError(f"{model_file(model_name, modelica_dir)}: cannot flatten '{model_name}': {exc}") from None
    cls = flat.classes[model_name]
    info = {}
    for name, sym in cls.symbols.items():
        unit = getattr(getattr(sym, "unit", None), "value", None)
        info[name] = SymbolInfo(name, unit or None, (sym.comment or "").strip(), tuple(sym.prefixes))
    return info


def read_experiment(model_name: str, modelica_dir: Path = MODELICA_DIR) -> dict[str, float]:
    """The model's annotation(experiment(...)), which pymoca ignores."""
    text = read_source(model_file(model_name, modelica_dir))
    m = re.search(r"experiment\s*\(([^)]*)\)", text)
    exp = {"StartTime": 0.0, "StopTime": 1.0, "Tolerance": 1e-6, "Interval": 1e-3}
    if m:
        for key, val in re.findall(r"(\w+)\s*=\s*([-+0-9.eE]+)", m.group(1)):
            exp[key] = float(val)
    return exp


def transfer(model_name: str, modelica_dir: Path = MODELICA_DIR):
    """pymoca's CasADi model of `model_name` (arrays expanded to scalars), generated from the files of
    `source_files`, parsed once by `_parse_all` (syntax errors with file and line). Why not pymoca's
    transfer_model: it parses every .mo file below the folder again (os.walk), so a stray broken copy beside the
    package failed the model, and every file was parsed twice."""
    from pymoca.backends.casadi.api import generate_model

    _install_pymoca_shims()
    path = model_file(model_name, modelica_dir)
    root = _parse_all(modelica_dir)
    try:
        # no check_balanced: pymoca's check is a bare log line ("System is not balanced") before our own message,
        # which translate_plant gives with the file and the unknowns or equations in excess
        return generate_model(root, model_name, {"expand_vectors": True, "check_balanced": False})
    except ModelicaError:
        raise
    except KeyError as exc:
        # pymoca's translation looks every name of an equation up in the flattened model: a KeyError is a name
        # that no class declares, a typo or the iterator of a reduction (sum(... for i in ...)); say where it is
        name = str(exc.args[0]) if exc.args else ""
        raise ModelicaError(
            f"{path}: pymoca cannot translate '{model_name}': the name '{name}' is not declared"
            f"{_where_written(name, modelica_dir)}. Either it is misspelt, or it is the iterator of a "
            "construct pymoca does not support, such as a reduction sum(... for i in ...)."
        ) from None
    except Exception as exc:
        if "before it was reached by the tree walker" in str(exc):
            # pymoca's failure on a when-clause or an event operator: name it (not on another failure, which an
            # event of another model of the package, a test bench, would have been blamed for)
            _raise_if_events(modelica_dir, model_name)
        semantic = re.search(r"Unknown function (\S+)|Extends name (\S+) not found|Type (\S+) of symbol \S+ not found",
                             str(exc))
        if semantic or type(exc).__name__ == "ModelicaSemanticError":
            # a name that no class declares (a misspelt function, base class or type): where it is written, not
            # the list of unsupported constructs, which does not apply
            name = next((g for g in semantic.groups() if g), "") if semantic else ""
            raise ModelicaError(f"{path}: pymoca cannot translate '{model_name}': {exc}"
                                f"{_where_written(name, modelica_dir)}") from None
        if "Wrong number or type of arguments" in str(exc):
            # CasADi's SWIG overload list (ten lines of MX prototypes) of a value that is no Real expression
            raise ModelicaError(f"{path}: pymoca cannot translate '{model_name}': an equation or binding holds a value "
                                "that is not a Real expression (a String, or a Boolean where a Real is expected)"
                                ) from None
        raise ModelicaError(
            f"{path}: pymoca cannot translate '{model_name}' ({type(exc).__name__}: {exc}). "
            "Supported: scalar statements in functions, for-loops and matrix equations in equation "
            "sections; not supported: for-loops or indexed assignment in functions, reductions "
            "such as sum(... for ...)."
        ) from None


def _where_written(name: str, modelica_dir: Path) -> str:
    """' (written at F:L, ...)': the code lines of the package's .mo files (strings and comments left out, also
    multi-line ones) that contain the name's last part."""
    if not name:
        return ""
    word = re.compile(rf"(?<![\w.]){re.escape(name.rsplit('.', 1)[-1])}\b")
    spots = []
    for path in source_files(modelica_dir):
        code = _code_only(read_source(path))
        spots += [f"{path}:{i}" for i, line in enumerate(code.splitlines(), 1) if word.search(line)]
    return f" (written at {', '.join(spots[:5])})" if spots else ""


def scalar_base(name: str) -> str:
    """'q[2]' -> 'q' (flattened symbol that an expanded array element belongs to)."""
    return name.split("[", 1)[0]


