"""Typed errors. The CLI turns any :class:`SemantifyError` into one line and a non-zero exit.

Every message should name the problem and the fix, e.g.
``no SMPL-X file found: looked for SMPLX_NEUTRAL.npz in ~/models; get it from https://...``.
"""

from __future__ import annotations


class SemantifyError(Exception):
    """Base of every error a user can cause; its message is shown as it is."""


class UnknownNameError(SemantifyError, KeyError):
    """A registry name that is not registered; the message lists what is."""

    def __str__(self) -> str:  # KeyError would add quotes around the message
        return str(self.args[0]) if self.args else ""


class DuplicateNameError(SemantifyError):
    """Two plugins registered the same name in one registry."""


class PluginLoadError(SemantifyError):
    """A plugin failed to import or to register (raised only in strict mode)."""


class DescriptorSetError(SemantifyError):
    """A descriptor list is empty, has duplicates or blank entries, or cannot be read."""


class ModelFileError(SemantifyError):
    """A model file is damaged, truncated, of the wrong model, or has wrong keys or shapes."""


class ModelFilesNotFoundError(ModelFileError):
    """A model's files are not in any of the places looked in."""


class UnsafeModelFileError(ModelFileError):
    """A pickle asks for a global that is not on the allow-list; nothing from it was run."""


class RendererError(SemantifyError):
    """A renderer cannot start (no OpenGL) or was given bad input."""


class ScorerError(SemantifyError):
    """A scorer cannot load its weights or cannot score a descriptor."""


class DatasetError(SemantifyError):
    """A dataset folder is missing, damaged, or made with other settings."""


class SelectionError(SemantifyError):
    """Descriptor selection cannot run on the given scores."""


class BundleError(SemantifyError):
    """A mapper bundle is missing, damaged, or of a newer format."""


class InputError(SemantifyError):
    """A bad value from the user (an option, an image, a slider name)."""


class EngineError(SemantifyError):
    """A compute engine cannot start (Ray not installed, no cluster at the address, too few
    resources) or one of its workers failed for a reason retries cannot fix."""
