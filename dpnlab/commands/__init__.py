"""The commands of ``dpnlab``, one module each (``dpnlab.cli`` parses and dispatches)."""
