"""``eamp`` (the console script) and ``python -m eamp``."""

import sys


def main() -> None:
    """Run the CLI; a Ctrl-C while its modules are still importing (the first second or so)
    ends with 130, as one later does, instead of an import traceback."""
    try:
        from eamp.cli import app
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        raise SystemExit(130) from None
    app(prog_name="eamp")


if __name__ == "__main__":
    main()
