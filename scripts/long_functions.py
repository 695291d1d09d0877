#!/usr/bin/env python3
"""Lists Rust functions longer than a limit (default 120 lines) and files longer than 600.

A function's length is counted from the line of its `fn` keyword to the line of the brace
that closes its body, inclusive (doc comments and attributes above it are not counted).
Braces inside string and char literals and comments are skipped. Tests (`#[cfg(test)]`
modules, inline or in their own file, `#[cfg(test)] mod both;`) are left out: `--tests`
counts them too. A file's length outside tests is its lines before its `#[cfg(test)]`
module.

    scripts/long_functions.py [--limit 120] [--file-limit 600] [--tests] server/src client/src
"""
import argparse
import pathlib
import re
import sys

FN = re.compile(r"^\s*(pub(\([^)]*\))?\s+)?(const\s+)?(async\s+)?(unsafe\s+)?(extern\s+\"[^\"]*\"\s+)?fn\s+(\w+)")


def strip(line, state):
    """The line with literals and comments blanked; `state` carries block comments."""
    out, i, n = [], 0, len(line)
    while i < n:
        if state["block"]:
            end = line.find("*/", i)
            if end < 0:
                return "".join(out), state
            state["block"], i = False, end + 2
            continue
        c = line[i]
        if line.startswith("//", i):
            break
        if line.startswith("/*", i):
            state["block"], i = True, i + 2
            continue
        if c == '"' or (c == "r" and re.match(r'r#*"', line[i:])):
            m = re.match(r'r(#*)"', line[i:])
            if m:
                close = '"' + m.group(1)
                end = line.find(close, i + len(m.group(0)))
                i = n if end < 0 else end + len(close)
                continue
            j = i + 1
            while j < n and line[j] != '"':
                j += 2 if line[j] == "\\" else 1
            i = j + 1
            continue
        if c == "'":
            m = re.match(r"'(\\.|[^\\'])'", line[i:]) or re.match(r"'\\u\{[0-9a-fA-F]+\}'", line[i:])
            if m:
                i += len(m.group(0))
                continue
        out.append(c)
        i += 1
    return "".join(out), state


def functions(path, tests):
    lines = path.read_text().splitlines()
    state = {"block": False}
    stack, found, depth, skip_from = [], [], 0, None
    for no, raw in enumerate(lines, 1):
        code, state = strip(raw, state)
        if not tests and skip_from is None and re.match(r"^\s*#\[cfg\(test\)\]", raw):
            skip_from = depth
        m = FN.match(code)
        if m and skip_from is None:
            stack.append((m.group(7), no, depth, False))
        for ch in code:
            if ch == "{":
                depth += 1
                if stack and not stack[-1][3] and stack[-1][2] == depth - 1:
                    name, start, d, _ = stack[-1]
                    stack[-1] = (name, start, d, True)
            elif ch == "}":
                depth -= 1
                if stack and stack[-1][3] and depth == stack[-1][2]:
                    name, start, _, _ = stack.pop()
                    found.append((name, start, no - start + 1))
            elif ch == ";" and stack and not stack[-1][3] and depth == stack[-1][2]:
                stack.pop()  # a declaration without a body (a trait's)
        if skip_from is not None and depth < skip_from:
            skip_from = None
    return found, len(lines)


def test_module_files(roots):
    """Files that are `#[cfg(test)] mod name;` modules of another file."""
    found = set()
    for root in roots:
        for path in pathlib.Path(root).rglob("*.rs"):
            lines = path.read_text().splitlines()
            for prev, line in zip(lines, lines[1:]):
                m = re.match(r"^\s*mod (\w+);", line)
                if m and re.match(r"^\s*#\[cfg\(test\)\]", prev):
                    base = path.parent if path.name in ("mod.rs", "lib.rs", "main.rs") else path.with_suffix("")
                    for candidate in (base / f"{m.group(1)}.rs", base / m.group(1) / "mod.rs"):
                        found.add(candidate.resolve())
    return found


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--limit", type=int, default=120)
    p.add_argument("--file-limit", type=int, default=600)
    p.add_argument("--tests", action="store_true")
    p.add_argument("roots", nargs="+")
    a = p.parse_args()
    long_fns, long_files = [], []
    test_files = set() if a.tests else test_module_files(a.roots)
    for root in a.roots:
        for path in sorted(pathlib.Path(root).rglob("*.rs")):
            if path.resolve() in test_files:
                continue
            found, total = functions(path, a.tests)
            long_fns += [(n, path, name, start) for name, start, n in found if n > a.limit]
            code = total
            if not a.tests:
                text = path.read_text().splitlines()
                cut = next(
                    (i for i, (l, n) in enumerate(zip(text, text[1:] + [""]))
                     if re.match(r"^#\[cfg\(test\)\]", l) and re.match(r"^mod \w+ \{", n)),
                    None,
                )
                code = cut if cut is not None else total
            if code > a.file_limit:
                long_files.append((code, path))
    for n, path, name, start in sorted(long_fns, reverse=True):
        print(f"{path}:{start}: fn {name}: {n} lines")
    for n, path in sorted(long_files, reverse=True):
        print(f"{path}: {n} lines (outside tests)")
    sys.exit(1 if long_fns or long_files else 0)


if __name__ == "__main__":
    main()
