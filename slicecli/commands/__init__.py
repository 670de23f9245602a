"""Click commands; each is a thin layer over one stage module's ``main``; the options several
share are in :mod:`slicecli.commands.options`."""
