"""The docs' generated parts: numbers quoted from ``results/*.json`` and the
configuration and command-line references, kept current by one command.

``python -m jdvs.docs`` rewrites README.md and docs/*.md in place;
``python -m jdvs.docs --check`` changes nothing and exits 1, listing every
stale spot, when a page disagrees with the results or the code (the test
suite runs the check, so a number that moves in results/ and not in the docs
fails it).

Two kinds of markers, invisible when the Markdown is rendered:

* a number: ``<!-- value results/reproduce.json wall_s .0f -->110<!-- /value -->``
  is the JSON file (from the repository root), the key path (dots; list
  indices as numbers; ``a.b.0.c``) and a Python format spec; an optional
  fifth field scales the value first (``*100`` for a percentage);
* a block: ``<!-- generated config-reference -->...<!-- /generated -->``,
  with ``config-reference`` (:func:`jdvs.config.describe`, as ``jdvs config
  --reference`` prints it), ``cli-reference`` (every command's ``--help``) or
  ``table:results/table1.md`` (the first Markdown table of that results file,
  verbatim);
* a table built from a JSON list of records:
  ``<!-- generated rows:results/sensitivity.json cases | case=case | mean px=mean_px_error:.2f -->``
  is the file, the key of the list, then one ``header=key[:format]`` per
  column, the key relative to each record (a list value is joined with " / ").

A quoted duration (a key ending in ``_s``) that a rerun of its command has
rewritten in a git checkout is warned about, not failed (:func:`stale`).
The check also warns (without failing) about each quoted JSON result whose
``provenance`` (:mod:`jdvs.provenance`) is missing or names other code than
the checkout's: a result that older code made, to be regenerated with the
command that wrote it (CONTRIBUTING.md says when).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import subprocess
import sys
from typing import Callable

VALUE = re.compile(r"<!-- value (\S+) (\S+) (\S+)(?: \*(\S+))? -->(.*?)<!-- /value -->", re.S)
BLOCK = re.compile(r"(<!-- generated (\S+(?: [^\n]*?)?) -->\n)(.*?)(<!-- /generated -->)", re.S)


class DocsError(ValueError):
    """A marker that cannot be filled: its file, key or block name is unknown."""


def pages(root: str) -> list[str]:
    """README.md and docs/*.md under ``root``, repository-relative, sorted."""
    found = ["README.md"] + sorted(os.path.relpath(p, root)
                                   for p in glob.glob(os.path.join(root, "docs", "*.md")))
    return [p for p in found if os.path.isfile(os.path.join(root, p))]


def lookup(data, key: str):
    """``data`` at the dotted ``key`` (list indices as numbers)."""
    for part in key.split("."):
        if isinstance(data, list):
            data = data[int(part)]
        else:
            data = data[part]
    return data


def _load(root: str, path: str, cache: dict):
    """The JSON file ``path`` (repository-relative), read once per ``cache``."""
    if path not in cache:
        try:
            with open(os.path.join(root, path)) as fh:
                cache[path] = json.load(fh)
        except OSError as exc:
            raise DocsError(f"{path}: {exc.strerror}") from None
    return cache[path]


def _get(data, key: str, where: str):
    """``lookup(data, key)``, or a DocsError naming ``where`` and the key."""
    try:
        return lookup(data, key)
    except (KeyError, IndexError, ValueError, TypeError):
        raise DocsError(f"{where} no key {key!r}") from None


def _format(x, fmt: str) -> str:
    """A number with ``fmt``; a string (``"inf"`` as the results write it) or a flag as it is;
    None (a value not defined, e.g. a mean over no tracked cell) as "-"."""
    if x is None:
        return "-"
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return format(x, fmt)
    return str(x)


def value_text(root: str, path: str, key: str, fmt: str, scale: str | None, cache: dict) -> str:
    """The number at ``key`` of the JSON file ``path``, formatted with ``fmt``."""
    x = _get(_load(root, path, cache), key, f"{path}:")
    if scale is not None:
        x = x * float(scale)
    return _format(x, fmt)


def cli_reference() -> str:
    """Every jdvs command's ``--help``, one code block each."""
    from jdvs.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = ["```text\n" + _plain_help(parser) + "```\n"]
    for name, p in sub.choices.items():
        out.append(f"### `jdvs {name}`\n\n```text\n" + _plain_help(p) + "```\n")
    return "\n".join(out)


def _plain_help(parser: argparse.ArgumentParser) -> str:
    # a fixed width, so that the text does not depend on the terminal that runs the check
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        return parser.format_help()
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def _config_reference() -> str:
    from jdvs import config as cfgmod

    return cfgmod.describe(markdown=True)


BLOCKS: dict[str, Callable[[], str]] = {"config-reference": _config_reference,
                                        "cli-reference": cli_reference}


def first_table(root: str, path: str) -> str:
    """The first Markdown table (its contiguous ``|`` lines) of the file ``path``."""
    try:
        with open(os.path.join(root, path)) as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise DocsError(f"{path}: {exc.strerror}") from None
    start = next((i for i, line in enumerate(lines) if line.startswith("|")), None)
    if start is None:
        raise DocsError(f"{path}: no Markdown table")
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    return "\n".join(lines[start:end]) + "\n"


def rows_table(root: str, spec: str, cache: dict) -> str:
    """The Markdown table of ``rows:FILE KEY | header=key[:fmt] | ...``: one
    row per record of the list at KEY, formatted columns right-aligned."""
    head, *columns = [part.strip() for part in spec.split("|")]
    path, _, key = head.partition(" ")
    key = key.strip()
    if not columns or not key or any("=" not in c for c in columns):
        raise DocsError(f"rows:{spec}: write rows:FILE KEY | header=key[:format] | ...")
    records = _get(_load(root, path, cache), key, f"{path}:")
    parsed = [(h.strip(),) + tuple(k.strip().partition(":")[::2]) for h, k in
              (c.split("=", 1) for c in columns)]

    def cell(record, k, fmt):
        x = _get(record, k, f"{path}: a record of {key!r} has")
        return " / ".join(_format(v, fmt) for v in (x if isinstance(x, list) else [x]))

    lines = ["| " + " | ".join(h for h, _, _ in parsed) + " |",
             "|" + "|".join("---:" if fmt else "---" for _, _, fmt in parsed) + "|"]
    lines += ["| " + " | ".join(cell(r, k, fmt) for _, k, fmt in parsed) + " |" for r in records]
    return "\n".join(lines) + "\n"


def block_text(root: str, name: str, cache: dict) -> str:
    """The generated content of the block ``name``."""
    if name.startswith("table:"):
        return first_table(root, name[len("table:"):])
    if name.startswith("rows:"):
        return rows_table(root, name[len("rows:"):], cache)
    if name not in BLOCKS:
        raise DocsError(f"unknown generated block {name!r} (known: {', '.join(BLOCKS)}, "
                        "table:FILE, rows:FILE KEY | header=key[:format] | ...)")
    return BLOCKS[name]()


def sources(text: str) -> set[str]:
    """The results files (repository-relative) that ``text``'s markers read."""
    files = {m[0] for m in VALUE.findall(text)}
    for name in (m[1] for m in BLOCK.findall(text)):
        if name.startswith("table:"):
            files.add(name[len("table:"):])
        elif name.startswith("rows:"):
            files.add(name[len("rows:"):].split()[0])
    return files


def render(root: str, text: str, cache: dict) -> str:
    """``text`` with every marker's content regenerated."""
    def block(m):
        return m.group(1) + block_text(root, m.group(2), cache) + m.group(4)

    def value(m):
        new = value_text(root, m.group(1), m.group(2), m.group(3), m.group(4), cache)
        return m.group(0)[:m.start(5) - m.start(0)] + new + "<!-- /value -->"

    return VALUE.sub(value, BLOCK.sub(block, text))


def _mismatches(root: str) -> list[tuple[str, bool]]:
    """(``page:line: what``, tolerated) for each marker whose content is not
    what it would be generated as; tolerated: a duration (see :func:`stale`)."""
    cache, out = {}, []
    for page in pages(root):
        with open(os.path.join(root, page)) as fh:
            text = fh.read()
        for m in list(VALUE.finditer(text)) + list(BLOCK.finditer(text)):
            line = text.count("\n", 0, m.start()) + 1
            try:
                new = render(root, m.group(0), cache)
            except DocsError as exc:
                out.append((f"{page}:{line}: {exc}", False))
                continue
            if new != m.group(0):
                what = (f"{m.group(1)} {m.group(2)}: the page says {m.group(5)!r}, the file "
                        f"{VALUE.match(new).group(5)!r}" if m.re is VALUE else f"block {m.group(2)}")
                timing = (m.re is VALUE and m.group(2).split(".")[-1].endswith("_s")
                          and rewritten(root, m.group(1)))
                out.append((f"{page}:{line}: {what}", timing))
    return out


def stale(root: str) -> list[str]:
    """``page:line: what`` for each marker whose content is not what it would
    be generated as. A duration (a key ending in ``_s``) in a result that the
    checkout has rewritten since its last commit is not stale but retimed
    (:func:`retimed`): rerunning a committed command on this machine measures
    another wall time, and README's main job followed by its test command must
    pass; in a clean checkout (CI) every quoted duration must equal its file."""
    return [what for what, timing in _mismatches(root) if not timing]


def retimed(root: str) -> list[str]:
    """The quoted durations that differ from a rewritten result (see :func:`stale`)."""
    return [what for what, timing in _mismatches(root) if timing]


def rewritten(root: str, path: str) -> bool:
    """Whether ``path`` differs from its committed version in the git checkout
    at ``root`` (False outside git, or for a file git does not track)."""
    try:
        tracked = subprocess.run(["git", "-C", root, "ls-files", "--error-unmatch", "--", path],
                                 capture_output=True).returncode == 0
        return tracked and subprocess.run(["git", "-C", root, "diff", "--quiet", "HEAD", "--", path],
                                          capture_output=True).returncode == 1
    except OSError:  # no git
        return False


def quoted_results(root: str) -> list[str]:
    """The JSON results that the pages quote (value and rows markers), sorted."""
    found = set()
    for page in pages(root):
        with open(os.path.join(root, page)) as fh:
            text = fh.read()
        found.update(m.group(1) for m in VALUE.finditer(text))
        found.update(m.group(2).split()[0][len("rows:"):] for m in BLOCK.finditer(text)
                     if m.group(2).startswith("rows:"))
    return sorted(p for p in found if p.endswith(".json"))


def outdated(root: str) -> list[str]:
    """``file: why`` for each quoted result made by code other than the
    checkout's (its provenance's code_version differs), or that records none."""
    from jdvs.provenance import code_version

    now, out = code_version(), []
    for path in quoted_results(root):
        try:
            data = _load(root, path, {})
        except DocsError:
            continue  # stale() reports it
        made = data.get("provenance", {}).get("code_version") if isinstance(data, dict) else None
        if made != now:
            out.append(f"{path}: made by {made or 'code that recorded no provenance'}, "
                       f"not this code ({now})")
    return out


def write(root: str) -> list[str]:
    """Regenerate every page in place; the pages that changed."""
    from jdvs.files import atomic_write

    cache, changed = {}, []
    for page in pages(root):
        path = os.path.join(root, page)
        with open(path) as fh:
            text = fh.read()
        new = render(root, text, cache)
        if new != text:
            atomic_write(path, new)
            changed.append(page)
    return changed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jdvs.docs", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a page is stale")
    ap.add_argument("--root", default=".",
                    help="the repository root, with README.md and results/ (default: the working "
                         "directory; the tool reads the checkout, never the installed package)")
    args = ap.parse_args(argv)
    if not os.path.isfile(os.path.join(args.root, "README.md")):
        print(f"jdvs.docs: {os.path.abspath(args.root)} has no README.md; run it from the "
              "repository root or give --root", file=sys.stderr)
        return 2
    if args.check:
        old = outdated(args.root)
        for line in old:
            print(f"warning: {line}", file=sys.stderr)
        if old:
            print(f"{len(old)} quoted result(s) older than the code: regenerate them with the "
                  "commands that wrote them when their numbers may have moved (CONTRIBUTING.md)",
                  file=sys.stderr)
        for line in retimed(args.root):
            print(f"warning: {line} (a rerun's wall time; python -m jdvs.docs quotes it)",
                  file=sys.stderr)
        bad = stale(args.root)
        for line in bad:
            print(line, file=sys.stderr)
        if bad:
            print(f"{len(bad)} stale spot(s): run python -m jdvs.docs", file=sys.stderr)
        return 1 if bad else 0
    try:
        changed = write(args.root)
    except DocsError as exc:
        print(f"jdvs.docs: {exc}", file=sys.stderr)
        return 2
    print("updated: " + (", ".join(changed) if changed else "nothing (all current)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
