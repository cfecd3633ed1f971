"""coperc: V2V collaborative perception simulator (see README.md)."""
