"""``python -m toolchain.realise``: moved to ``toolchain.research.realise``; this keeps the
command that committed results record running."""

from toolchain.research.realise import main

if __name__ == "__main__":
    raise SystemExit(main())
