"""The one error of the exports and imports."""


class ExportError(ValueError):
    """An export or import refused; the message is one line naming the store, folder, file or field."""
