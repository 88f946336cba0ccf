import sys

try:
    from tracker.cli import main
except KeyboardInterrupt:  # Ctrl-C while the package is still importing: nothing started
    print("interrupted", file=sys.stderr)
    sys.exit(130)

sys.exit(main())
