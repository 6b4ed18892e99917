"""Expected errors: each carries a message for the user, and the CLI turns it into a clean exit."""


class CompanionError(Exception):
    """An expected failure, reported without a traceback."""

    exit_code = 1


class ConfigError(CompanionError):
    """A bad configuration value; the message names the key (e.g. ``controller.paper.rho``)."""

    exit_code = 2

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}" if key else message)


class MissingExtraError(CompanionError):
    """A feature whose optional dependency is not installed; the message names the extra to install."""

    exit_code = 2

    def __init__(self, feature: str, module: str, extra: str):
        super().__init__(f"{feature} needs {module}, which is not installed: pip install 'slungload[{extra}]'")
