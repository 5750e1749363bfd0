"""The one place regtool's version lives (setup.cfg reads it: ``version = attr: regtool._version.__version__``)."""
__version__ = "0.2.0"
