"""loctool's command line: thin commands over loctool.formats and loctool.pipeline."""
