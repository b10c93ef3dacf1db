"""The package version, in a module of its own so library code can read it without importing
the package's public API (``semantify/__init__.py``)."""

__version__ = "0.1.0"

#: the distribution's name on PyPI (``pip install semantify-3dmm``): ``semantify`` there is an unrelated
#: project; the import name and the command stay ``semantify``
DISTRIBUTION = "semantify-3dmm"
