"""Click commands; each is a thin layer over one stage module's ``main``."""
