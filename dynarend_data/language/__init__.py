"""Language encoders for the trainer: instruction text -> token features (see :mod:`dynarend_data.language.base`)."""

from dynarend_data.language.base import LanguageEncoder

__all__ = ["LanguageEncoder"]
