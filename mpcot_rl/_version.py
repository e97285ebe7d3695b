"""The package version (its own module, so that submodules can read it without importing the
package's lazy re-exports)."""

__version__ = "0.1.0"
