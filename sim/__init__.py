"""DART simulator of SUPERball v2 (issue 3). Imports dartpy lazily, only where a world is built."""
