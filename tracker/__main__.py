import sys

try:
    from tracker.cli import entry
except KeyboardInterrupt:  # Ctrl-C while the package is still importing: nothing started
    print("interrupted", file=sys.stderr)
    sys.exit(130)

entry()
