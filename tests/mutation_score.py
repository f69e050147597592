"""`make mutants`' score: the mutants of the run's patterns in `mutmut results --all true`
(read from stdin), counted by status, and every survivor named.

    mutmut results --all true | python tests/mutation_score.py [--equivalent FILE --mutants-dir DIR] PATTERN...

``--equivalent`` names a list of equivalent mutants (tests/mutants_equivalent.txt: ``function |
text of the mutated line | why``, the function as mutmut names it without ``__mutmut_<n>``,
whose numbers shift with coverage). A survivor of a listed function whose code in ``DIR``
(mutmut's mutants/ tree) holds one of the listed texts is counted ``equivalent`` and left out
of the score; a listed text no survivor holds any more is reported as stale. Prints the score over
the checked mutants and how many are not checked yet; ``--unchecked`` prints only the names
of the not-checked mutants (one a line, for resuming a run).
"""

from __future__ import annotations

import argparse
import collections
import fnmatch
import sys
from pathlib import Path


def read_equivalent(path: Path) -> dict[str, list[str]]:
    """function -> texts of its equivalent mutants, from ``function | text | reason`` lines."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        func, rest = line.split(" | ", 1)
        text, _reason = rest.rsplit(" | ", 1)
        out.setdefault(func.strip(), []).append(text.strip())
    return out


def mutant_source(mutants_dir: Path, name: str) -> str:
    """The source of mutant ``name``'s function in mutmut's mutants/ tree ('' when absent)."""
    module, _, func = name.rpartition(".")
    path = mutants_dir / (module.replace(".", "/") + ".py")
    if not path.is_file():
        return ""
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if line.lstrip().startswith(f"def {func}("):
            indent = len(line) - len(line.lstrip())
            body = [line]
            for nxt in lines[i + 1:]:
                if nxt.strip() and len(nxt) - len(nxt.lstrip()) <= indent:
                    break
                body.append(nxt)
            return "\n".join(body)
    return ""


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--equivalent", type=Path)
    ap.add_argument("--mutants-dir", type=Path, default=Path("mutants/mutants"))
    ap.add_argument("--unchecked", action="store_true", help="print only the not-checked mutants' names")
    ap.add_argument("patterns", nargs="+")
    args = ap.parse_args(argv)
    rows = [line.strip().rsplit(": ", 1) for line in sys.stdin if ": " in line]
    sel = [(name, status) for name, status in rows if any(fnmatch.fnmatch(name, p) for p in args.patterns)]
    if args.unchecked:
        for name, status in sel:
            if status == "not checked":
                print(name)
        return 0
    equivalent = read_equivalent(args.equivalent) if args.equivalent else {}
    used = set()
    for i, (name, status) in enumerate(sel):
        func = name.rsplit("__mutmut_", 1)[0]
        if status == "survived" and func in equivalent:
            code = mutant_source(args.mutants_dir, name)
            hit = [t for t in equivalent[func] if t in code]
            if hit:
                sel[i] = (name, "equivalent")
                used.update((func, t) for t in hit)
    stale = [(f, t) for f, texts in equivalent.items() for t in texts if (f, t) not in used
             and any(n.startswith(f + "__mutmut_") for n, _ in sel)]
    count = collections.Counter(status for _, status in sel)
    checked = sum(n for s, n in count.items() if s not in ("not checked", "equivalent"))
    killed = count["killed"] + count["timeout"]
    print("mutants:", len(sel), dict(sorted(count.items())))
    print(f"killed {killed} of {checked} checked ({100.0 * killed / max(1, checked):.1f} %), "
          f"{count['equivalent']} equivalent left out, {count['not checked']} not checked")
    for name, status in sel:
        if status not in ("killed", "timeout", "not checked", "equivalent"):
            print(f"  {status}: {name}")
    for func, text in stale:
        print(f"  listed as equivalent, but no surviving mutant of {func} holds {text!r}"
              " (killed, not checked or changed)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
