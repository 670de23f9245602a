"""Dataset readers. :mod:`slicecli.datasets.vigor`: the VIGOR layout (real and synthetic)."""
