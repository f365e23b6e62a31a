"""The keys of a config dataclass with their one-line docs, read from the dataclasses' docstrings.

A config class documents its fields in an ``Attributes:`` section (Google style), one entry per field or
one for several (``lr, betas, weight_decay: AdamW.``); :func:`attribute_docs` reads it, and
:func:`config_keys` walks the nested sections (``optim.lr``), so ``aed-rl train --help`` lists every key
without a copy of the docs to keep in step.

Examples:
    >>> from dataclasses import dataclass, field
    >>> @dataclass
    ... class Inner:
    ...     '''Inner section.
    ...
    ...     Attributes:
    ...         lr, decay: the optimiser's ``lr`` and decay. Longer words
    ...             that run on.
    ...     '''
    ...     lr: float = 0.1
    ...     decay: float = 0.0
    >>> @dataclass
    ... class Outer:
    ...     '''Outer.
    ...
    ...     Attributes:
    ...         steps: how many (see :class:`~a.b.Inner`).
    ...     '''
    ...     steps: int = 3
    ...     inner: Inner = field(default_factory=Inner)
    >>> attribute_docs(Inner)
    {'lr': "the optimiser's lr and decay.", 'decay': "the optimiser's lr and decay."}
    >>> for key in config_keys(Outer()):
    ...     print(key)
    ConfigKey(name='steps', default='3', doc='how many (see Inner).')
    ConfigKey(name='inner.lr', default='0.1', doc="the optimiser's lr and decay.")
    ConfigKey(name='inner.decay', default='0.0', doc="the optimiser's lr and decay.")
"""
from __future__ import annotations

import dataclasses
import inspect
import re
import textwrap
from typing import NamedTuple

__all__ = ["ConfigKey", "attribute_docs", "config_keys", "keys_text", "one_line"]

_ROLE = re.compile(r":\w+:`~?([^`]+)`")  # :class:`~a.b.C` -> a.b.C (the tilde: the last part only)


class ConfigKey(NamedTuple):
    """One config key: dotted ``name``, its ``default`` as written in TOML-ish text, its one-line ``doc``."""

    name: str
    default: str
    doc: str


def one_line(text: str) -> str:
    """The first sentence of ``text`` (up to a full stop outside parentheses), its reST markup stripped:
    a role ``:class:`~a.B``` becomes ``B`` (``a.B`` without the tilde), a literal ````x```` becomes ``x``.

    Examples:
        >>> one_line("the :class:`~aed_rl.data.HistoryDropout` rate (paper App. H.2). More.")
        'the HistoryDropout rate (paper App. H.2).'
    """
    text = _ROLE.sub(lambda m: m.group(1).rsplit(".", 1)[-1] if "~" in m.group(0) else m.group(1), text)
    text = " ".join(text.replace("``", "").split())
    depth = 0
    for i, char in enumerate(text):  # the first full stop outside parentheses ("(paper App. H.2)" runs on)
        depth += (char == "(") - (char == ")")
        if char == "." and depth == 0 and text[i + 1: i + 2] in ("", " "):
            return text[: i + 1]
    return text


def attribute_docs(cls: type) -> dict[str, str]:
    """Field name -> one-line doc, from the ``Attributes:`` section of ``cls``'s docstring (``{}`` without one)."""
    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    if "Attributes:" not in lines:
        return {}
    entries: list[tuple[str, list[str]]] = []
    indent = None
    for line in lines[lines.index("Attributes:") + 1:]:
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        if depth < indent:  # the next section
            break
        if depth == indent and ":" in line:
            names, text = line.strip().split(":", 1)
            entries.append((names, [text]))
        elif entries:
            entries[-1][1].append(line.strip())
    return {name.strip(): one_line(" ".join(text)) for names, text in entries for name in names.split(",")}


def config_keys(config, prefix: str = "") -> list[ConfigKey]:
    """Every key of the config dataclass instance ``config``, nested sections (fields that are dataclasses)
    walked in field order, each with its default (the value in ``config``) and its doc."""
    docs = attribute_docs(type(config))
    keys = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            keys += config_keys(value, f"{prefix}{f.name}.")
        else:
            keys.append(ConfigKey(prefix + f.name, repr(value), docs.get(f.name, "")))
    return keys


def keys_text(keys: list[ConfigKey], note: str = "", column: int = 34, width: int = 110) -> str:
    """The keys as ``  name=default   doc`` lines under a heading (ending in ``note``), the docs wrapped in a
    column from ``column`` to ``width``."""
    lines = [f"config keys, as key=default (TOML keys of --config files, and key=value overrides{note}):"]
    for key in keys:
        head = f"  {key.name}={key.default}"
        body = textwrap.wrap(key.doc, width - column - 3) or [""]
        if len(head) > column:
            lines.append(head)
            head = ""
        lines.append(f"{head:<{column}} {body[0]}".rstrip())
        lines += [f"{'':<{column}} {rest}" for rest in body[1:]]
    return "\n".join(lines)
