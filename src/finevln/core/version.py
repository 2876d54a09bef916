"""The package version (bottom layer, so manifests can record it without importing finevln)."""

__version__ = "0.1.0"
