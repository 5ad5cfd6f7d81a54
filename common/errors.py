"""One exception family for everything a user or a peer can get wrong."""


class SGIError(Exception):
    """Base class of the errors this project raises for bad input.

    The command line turns any of these into a one-line message on stderr and
    exit status 2.
    """


class MeshError(SGIError):
    """A mesh file cannot be read, or the surface in it is not one SGI accepts."""


class SpectrumError(SGIError):
    """The eigen-solve or the tolerance rule cannot deliver what was asked."""


class FECError(SGIError):
    """A forward-error-correction block cannot be laid out, encoded or decoded as asked."""


class ChannelError(SGIError):
    """Loss-model parameters that do not describe a valid Gilbert-Elliott channel."""


class AllocationError(SGIError):
    """No protection allocation satisfies the budget and ordering constraints."""


class ParameterizationError(SGIError):
    """The cuts, the Ricci flow or the layout cannot give a valid parameterization."""


class CodecError(SGIError):
    """A JPEG 2000 codestream cannot be encoded to its target, parsed or spliced."""


class ContainerError(SGIError):
    """An ``.sgi`` file is truncated, corrupt, of an unknown version or inconsistent."""


class ConfigError(SGIError, ValueError):
    """A command-line or configuration value that cannot be parsed or is out of range."""


class ProtocolError(SGIError):
    """A datagram that is truncated, corrupt, of an unknown version or type, or inconsistent.

    The receive path counts and drops it: a peer's bytes never crash a session.
    """


class ConcealmentError(SGIError):
    """Lost pixels of a layer image cannot be concealed as asked (bad mask, method, or all lost)."""
