"""genls: generalized language Gaussian splatting (Gen-LangSplat) as a command-line toolkit."""

__version__ = "0.1.0"
