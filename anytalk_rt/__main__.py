"""``python -m anytalk_rt`` runs the CLI."""
import sys

from anytalk_rt.cli import main

sys.exit(main())
