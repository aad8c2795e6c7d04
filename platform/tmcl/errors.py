"""The core's errors that are the user's to fix, in a module that imports nothing (the config, the method
and preset registries, the output paths and the devices raise them; the CLI imports them without loading
torch)."""


class ConfigError(ValueError):
    """A configuration that cannot run; the message names the key and the allowed values."""


class DeviceError(RuntimeError):
    """``run.device`` names a device this process cannot use."""


class OutputPathError(OSError):
    """An output directory cannot be created; the message names it and how to fix it."""


class DiskFullError(OutputPathError):
    """A write met a full disk (or quota); the file it would have replaced is untouched."""


class InUseError(OutputPathError):
    """A run or sweep directory whose owner (another process) is still running."""


class StateFileError(ValueError):
    """A saved file (a model, a checkpoint) that is not one this version wrote, or cannot be read; one line
    naming the file and what to do."""
