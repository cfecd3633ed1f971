"""Communication: wire format, array codecs, link budget and the simulated channel (numpy only)."""
