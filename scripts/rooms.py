#!/usr/bin/env python3
"""The rooms check of docs/architecture.md: functions over N lines (default 80) outside test
modules, longest first, and files over 800 lines. A function whose doc comment gives a
reason ("(Long: ...)") says so.

    python3 scripts/rooms.py [N]
"""
import os
import re
import sys

N = int(sys.argv[1]) if len(sys.argv) > 1 else 80
FN = re.compile(r'\s*(pub(\([^)]*\))?\s+)?(async\s+)?(const\s+)?(unsafe\s+)?fn\s+(\w+)')


def code(line):
    """The line without strings, characters and comments (for counting braces)."""
    line = re.sub(r'"(\\.|[^"\\])*"', '""', line)
    line = re.sub(r"'(\\.|[^'\\])'", "''", line)
    return line.split('//')[0]


def functions(lines):
    """(length, first line, name) of every function before the file's test module."""
    end = len(lines)
    for i, l in enumerate(lines[:-1]):
        if l.strip() == '#[cfg(test)]' and re.match(r'\s*mod tests', lines[i + 1]):
            end = i
            break
    i = 0
    while i < end:
        m = FN.match(lines[i])
        if not m or lines[i].strip().startswith('//'):
            i += 1
            continue
        depth, started, j = 0, False, i
        while j < len(lines):
            c = code(lines[j])
            for ch in c:
                depth += {'{': 1, '}': -1}.get(ch, 0)
                started |= ch == '{'
            if (started and depth == 0) or (not started and c.rstrip().endswith(';')):
                break
            j += 1
        if started:
            yield j - i + 1, i + 1, m.group(6)
            i = j + 1
        else:
            i += 1


found, big = [], []
for root, _, files in os.walk('src'):
    for f in files:
        if not f.endswith('.rs'):
            continue
        p = os.path.join(root, f)
        lines = open(p).read().split('\n')
        if len(lines) > 800:
            big.append((len(lines), p))
        for n, line, name in functions(lines):
            if n > N:
                doc = lines[max(0, line - 6):line - 1]
                why = ' (reason given)' if any('(Long:' in d for d in doc) else ''
                found.append((n, f'{p}:{line} {name}{why}'))
for n, what in sorted(found, reverse=True):
    print(f'{n:4} lines  {what}')
for n, p in sorted(big, reverse=True):
    print(f'{n:4} lines  {p} (file)')
