"""Every Zenoh key expression used by teleassist, built from one prefix: :class:`Keys`.

All keys live under ``<prefix>/<namespace>/...`` (default ``teleassist/default/...``) and no key string is spelled
anywhere else; the keys and what travels on them are in docs/protocol.md, section 1.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "DEFAULT_NAMESPACE",
    "DEFAULT_PREFIX",
    "SERVICES",
    "Keys",
    "validate_chunk",
]

#: The four services, in kebab-case as in docker-compose and in their liveliness / health keys.
SERVICES: tuple[str, ...] = ("operator-console", "model-training", "assistance-fusion", "arm-simulation")

DEFAULT_PREFIX = "teleassist"
DEFAULT_NAMESPACE = "default"

# Characters that have a meaning in Zenoh key expressions ('*' wildcards, '$' sub-chunk wildcards, '?' and '#'
# selector parts, '/' the chunk separator), that no concrete chunk may hold.
_FORBIDDEN = frozenset("/*$?#")


def validate_chunk(value: object, what: str) -> str:
    """Check that ``value`` can be used as one concrete chunk of a key expression.

    Parameters
    ----------
    value : object
        The candidate chunk, e.g. a robot namespace or a service name.
    what : str
        What the value is, for the error message (``"namespace"``, ``"service"``).

    Returns
    -------
    chunk : str
        ``value`` unchanged.

    Raises
    ------
    ValueError
        If ``value`` is not a non-empty string free of ``/ * $ ? #`` and whitespace.
    """
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string, got {type(value).__name__} {value!r}")
    if not value:
        raise ValueError(f"{what} must be a non-empty string, got ''")
    bad = sorted({c for c in value if c in _FORBIDDEN or c.isspace()})
    if bad:
        raise ValueError(
            f"{what} {value!r} contains {', '.join(repr(c) for c in bad)}: a key chunk may not hold "
            "'/', '*', '$', '?', '#' or whitespace. Use letters, digits, '-', '_' or '.', e.g. 'left-arm'."
        )
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot namespace.

    Parameters
    ----------
    namespace : str, default="default"
        The robot namespace: one key chunk (no ``/ * $ ? #`` or whitespace).
    prefix : str, default="teleassist"
        The root of every key. May hold several chunks separated by ``/`` (``"lab3/teleassist"``), each a
        valid concrete chunk.

    Notes
    -----
    ==================  =============================================  =====================================
    attribute           key expression                                 use
    ==================  =============================================  =====================================
    operator_command    ``{base}/operator/command``                    ``OperatorCommand`` stream
    arm_state           ``{base}/arm/state``                           ``ArmState`` stream
    task_frames         ``{base}/arm/frames``                          ``TaskFrames`` stream
    frame_command       ``{base}/arm/frame_command``                   ``FrameCommand`` (moves a task frame)
    arm_mode            ``{base}/arm/mode``                            ``ArmModeCommand``
    reference           ``{base}/fusion/reference``                    ``Reference`` stream
    fusion_status       ``{base}/fusion/status``                       ``FusionStatus``
    active_model        ``{base}/model/active``                        ``ActiveModel`` put and queryable
    health(s)           ``{base}/health/{s}``                          ``Health`` queryable
    alive(s)            ``{base}/alive/{s}``                           liveliness token
    ==================  =============================================  =====================================

    with ``base = {prefix}/{namespace}``.
    """

    namespace: str = DEFAULT_NAMESPACE
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        validate_chunk(self.namespace, "namespace")
        if not isinstance(self.prefix, str) or not self.prefix:
            raise ValueError(f"prefix must be a non-empty string, got {self.prefix!r}")
        for chunk in self.prefix.split("/"):
            validate_chunk(chunk, f"prefix chunk of {self.prefix!r}")

    @property
    def base(self) -> str:
        """``{prefix}/{namespace}``, the root of this namespace's keys."""
        return f"{self.prefix}/{self.namespace}"

    @property
    def operator_command(self) -> str:
        """Operator commands (``OperatorCommand``), operator-console to assistance-fusion."""
        return f"{self.base}/operator/command"

    @property
    def arm_state(self) -> str:
        """Tool state of the arm (``ArmState``), arm-simulation to everyone."""
        return f"{self.base}/arm/state"

    @property
    def task_frames(self) -> str:
        """Current task-frame poses (``TaskFrames``), arm-simulation to everyone."""
        return f"{self.base}/arm/frames"

    @property
    def frame_command(self) -> str:
        """Requests to move a task frame in the simulation (``FrameCommand``)."""
        return f"{self.base}/arm/frame_command"

    @property
    def arm_mode(self) -> str:
        """Arm mode switches (``ArmModeCommand``)."""
        return f"{self.base}/arm/mode"

    @property
    def reference(self) -> str:
        """Fused reference with gains (``Reference``), assistance-fusion to arm-simulation."""
        return f"{self.base}/fusion/reference"

    @property
    def fusion_status(self) -> str:
        """Status of the fusion loop (``FusionStatus``)."""
        return f"{self.base}/fusion/status"

    @property
    def active_model(self) -> str:
        """The active task model (``ActiveModel``): put here on change, and served here by model-training."""
        return f"{self.base}/model/active"

    def health(self, service: str) -> str:
        """Health queryable of ``service`` (replies with ``Health``)."""
        return f"{self.base}/health/{validate_chunk(service, 'service')}"

    def alive(self, service: str) -> str:
        """Liveliness token of ``service``."""
        return f"{self.base}/alive/{validate_chunk(service, 'service')}"

    @property
    def alive_any(self) -> str:
        """Wildcard matching every service's liveliness token in this namespace."""
        return f"{self.base}/alive/*"

    @property
    def health_any(self) -> str:
        """Wildcard matching every service's health queryable in this namespace."""
        return f"{self.base}/health/*"

    def service_from_key(self, key: str) -> str | None:
        """The service name in an ``alive`` or ``health`` key of this namespace.

        Parameters
        ----------
        key : str
            A concrete key, e.g. the key expression of a liveliness sample.

        Returns
        -------
        service : str or None
            ``"assistance-fusion"`` for ``"teleassist/default/alive/assistance-fusion"``; None if ``key`` is
            not an ``alive`` or ``health`` key of this namespace.
        """
        key = str(key)
        for kind in ("alive", "health"):
            head = f"{self.base}/{kind}/"
            if key.startswith(head):
                rest = key[len(head) :]
                if rest and "/" not in rest:
                    return rest
        return None


def active_model_any(prefix: str = DEFAULT_PREFIX) -> str:
    """Wildcard matching the active-model key of every namespace, ``<prefix>/*/model/active``.

    model-training serves its queryable here, so one process answers for every robot.
    """
    return Keys(DEFAULT_NAMESPACE, prefix).active_model.replace(f"/{DEFAULT_NAMESPACE}/", "/*/", 1)


def link_thinned_any(prefix: str = DEFAULT_PREFIX) -> tuple[str, str]:
    """Wildcards of the 1 kHz streams of every namespace, the arm state and the references: what a robot site's
    router thins toward the link to the operator's site (docs/sites.md)."""
    keys, base = Keys(DEFAULT_NAMESPACE, prefix), f"/{DEFAULT_NAMESPACE}/"
    return keys.arm_state.replace(base, "/*/", 1), keys.reference.replace(base, "/*/", 1)


def namespace_from_active_model_key(key: str, prefix: str = DEFAULT_PREFIX) -> str | None:
    """The namespace of a concrete active-model key, or None if ``key`` is not one (e.g. a wildcard)."""
    head, tail = f"{prefix}/", "/model/active"
    key = str(key)
    if not (key.startswith(head) and key.endswith(tail)):
        return None
    namespace = key[len(head) : len(key) - len(tail)]
    try:
        return namespace if Keys(namespace, prefix).active_model == key else None
    except ValueError:
        return None
