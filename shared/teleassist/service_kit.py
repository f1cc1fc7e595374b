"""The service kit: settings declared once (flag, ``TELEASSIST_<NAME>``, type, default, bounds, help) and one runtime.

A service's ``Config`` subclasses :class:`ServiceSettings`; :func:`parse_settings` builds its argparse parser from
the fields (plus the Zenoh flags of :class:`ZenohSettings` when it has a ``zenoh`` field) and validates flags over
environment over defaults. :class:`ServiceRuntime` owns the stop event, the signals, the Zenoh session and health.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import threading
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import zenoh
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo

from teleassist.timing import poll_until
from teleassist.transport import MODES, HealthHandle, ZenohOptions, declare_health, read_credentials, zenoh_config

if TYPE_CHECKING:
    from teleassist.keys import Keys
    from teleassist.messages import Health

__all__ = ["LOG_FORMAT", "ServiceRuntime", "ServiceSettings", "ZenohSettings", "add_arguments", "configure_logging",
           "parse_settings", "run_cli", "setting", "settings_from_namespace", "stop_on_signals"]

logger = logging.getLogger(__name__)

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
S = TypeVar("S", bound="ServiceSettings")


def setting(default: Any = ..., help: str = "", *, flag: str | Sequence[str] | bool | None = None,
            env: str | Sequence[str] | bool | None = None, metavar: str | None = None,
            default_text: str | None = None, **constraints: Any) -> Any:
    """A field of a :class:`ServiceSettings`, its command-line flag and environment variable declared once.

    Parameters
    ----------
    default, help
        The default and the help text (``%(default)s``-free: the environment variable and the default are added).
    flag : str, sequence of str or False, optional
        The flag(s); default ``--<name-with-dashes>`` (a bool defaulting to True: ``--no-<name>``); False: none.
    env : str, sequence of str or False, optional
        The environment variable(s), first set wins; default ``TELEASSIST_<NAME>``; False: none.
    metavar, default_text : str, optional
        The flag's metavar, and the default as the help shows it (default: the default itself).
    **constraints
        Passed to :func:`pydantic.Field` (``gt``, ``ge``, ``le``, ``allow_inf_nan``, ...).
    """
    extra = {"flag": flag, "env": env, "metavar": metavar, "default_text": default_text}
    return Field(default, description=help, json_schema_extra=extra, **constraints)


def _extra(field: FieldInfo, key: str) -> Any:
    extra = field.json_schema_extra
    return extra.get(key) if isinstance(extra, dict) else None


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True, hide_input_in_errors=True)


class ServiceSettings(_Settings):
    """Base of a service's settings: frozen, validated, every field a :func:`setting`.

    Constructing it reads no environment (a plain constructor, as for tests); :func:`parse_settings` reads the
    command line and the environment (``TELEASSIST_<NAME>``).
    """

    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = setting("INFO", "logging level")

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, value: Any) -> Any:
        return value.upper() if isinstance(value, str) else value


class UrdfArmSettings(ServiceSettings):
    """The flags of an arm given by its URDF (``--robot urdf``), declared once for the services that take one."""

    urdf: str | None = setting(None, "--robot urdf: the arm's URDF file", metavar="PATH")
    tool_frame: str | None = setting(None, "--robot urdf: the link or joint the impedance acts on", metavar="NAME")
    base_frame: str | None = setting(None, "--robot urdf: a link fixed to the root that becomes the world",
                                     default_text="the URDF's root", metavar="NAME")
    locked_joints: tuple[str, ...] = setting((), "--robot urdf: joints locked at zero (fingers); repeatable or "
                                             "comma-separated", metavar="NAME")
    home: tuple[float, ...] | None = setting(None, "--robot urdf: home joint angles Q1,Q2,... in rad",
                                             default_text="the middle of the limits", metavar="Q")

    @field_validator("locked_joints", "home", mode="before")
    @classmethod
    def _split(cls, value: Any) -> Any:
        if isinstance(value, str):
            value = [value]
        if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
            return tuple(p.strip() for v in value for p in v.split(",") if p.strip())
        return value

    def urdf_problem(self, robot: str, needs_urdf: bool) -> str | None:
        """Why the URDF flags do not fit ``robot`` (which needs them or takes none), or None."""
        if needs_urdf and (self.urdf is None or self.tool_frame is None):
            return f"--robot {robot} needs --urdf PATH and --tool-frame NAME"
        if not needs_urdf and self.model_fields_set & {"urdf", "tool_frame", "base_frame", "locked_joints", "home"}:
            return f"--urdf, --tool-frame, --base-frame, --locked-joints and --home are for --robot urdf, not {robot}"
        return None

    @property
    def urdf_arm(self) -> dict[str, Any] | None:
        """The arm as ``make_robot("urdf", **urdf_arm)`` takes it (None without ``--urdf`` and ``--tool-frame``)."""
        if self.urdf is None or self.tool_frame is None:
            return None
        return {"path": self.urdf, "tool_frame": self.tool_frame, "base_frame": self.base_frame,
                "locked_joints": self.locked_joints, "home": self.home}


class ZenohSettings(_Settings):
    """The Zenoh flags shared by every service; :attr:`options` is their :class:`~teleassist.transport.ZenohOptions`.

    Without a configuration file the mode defaults to peer with multicast scouting on; with one, what the flags
    and the environment leave unset is left to the file.
    """

    zenoh_mode: Literal[MODES] | None = setting(None, "Zenoh mode", flag="--mode", default_text="peer")
    zenoh_connect: tuple[str, ...] = setting(
        (), "endpoint to connect to, e.g. tcp/127.0.0.1:7447; repeatable, comma-separated in the environment",
        flag="--connect", metavar="ENDPOINT")
    zenoh_listen: tuple[str, ...] = setting(
        (), "endpoint to listen on; repeatable, comma-separated in the environment", flag="--listen",
        metavar="ENDPOINT")
    zenoh_config: str | None = setting(None, "Zenoh json5 configuration file, applied before the flags above",
                                       flag="--config", env="ZENOH_CONFIG", metavar="FILE")
    zenoh_multicast_scouting: bool | None = setting(
        None, "do not discover peers by UDP multicast (use explicit --connect/--listen endpoints)",
        flag="--no-multicast-scouting", env=False)
    zenoh_credentials: str | None = setting(
        None, "file holding one 'user:password' line to log in to the router (or TELEASSIST_ZENOH_USER and "
        "TELEASSIST_ZENOH_PASSWORD); never pass the password itself on the command line",
        flag="--credentials", metavar="FILE")
    zenoh_user: str | None = setting(None, flag=False)
    zenoh_password: SecretStr | None = setting(None, flag=False)
    zenoh_tls_root_ca: str | None = setting(
        None, "CA certificate that signed the router's TLS certificate, for tls/ endpoints", flag="--tls-root-ca",
        metavar="FILE")
    zenoh_tls_cert: str | None = setting(None, "this service's certificate for mutual TLS, with --tls-key",
                                         flag="--tls-cert", metavar="FILE")
    zenoh_tls_key: str | None = setting(None, "the private key of --tls-cert", flag="--tls-key", metavar="FILE")
    _options: ZenohOptions = PrivateAttr()

    @field_validator("zenoh_connect", "zenoh_listen", mode="before")
    @classmethod
    def _split(cls, value: Any) -> Any:
        return tuple(p.strip() for p in value.split(",") if p.strip()) if isinstance(value, str) else value

    @model_validator(mode="after")
    def _build(self) -> ZenohSettings:
        unset = self.zenoh_config is None
        user, password = self.zenoh_user, self.zenoh_password and self.zenoh_password.get_secret_value()
        if self.zenoh_credentials is not None:
            user, password = read_credentials(self.zenoh_credentials)
        self._options = ZenohOptions(
            mode=self.zenoh_mode or ("peer" if unset else None), connect=self.zenoh_connect,
            listen=self.zenoh_listen, config_file=self.zenoh_config, user=user, password=password,
            multicast_scouting=True if self.zenoh_multicast_scouting is None and unset else
            self.zenoh_multicast_scouting, tls_root_ca=self.zenoh_tls_root_ca, tls_certificate=self.zenoh_tls_cert,
            tls_private_key=self.zenoh_tls_key)
        return self

    @property
    def options(self) -> ZenohOptions:
        return self._options


# ---------------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------------


def env_names(cls: type[ServiceSettings], name: str) -> list[str]:
    """The environment variables of field ``name`` (first set wins, upper case); [] if it has none."""
    field = cls.model_fields[name]
    env = _extra(field, "env")
    if env is False or not isinstance(field.json_schema_extra, dict):
        return []
    return [e.upper() for e in ([env] if isinstance(env, str) else env)] if env else [f"TELEASSIST_{name.upper()}"]


def _flags(name: str, field: FieldInfo) -> list[str]:
    flag = _extra(field, "flag")
    if flag is False or not isinstance(field.json_schema_extra, dict):
        return []
    if flag:
        return [flag] if isinstance(flag, str) else list(flag)
    return [("--no-" if field.default is True else "--") + name.replace("_", "-")]


def _choices(annotation: Any) -> tuple[Any, ...] | None:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        annotation = next(a for a in typing.get_args(annotation) if a is not type(None))
    return typing.get_args(annotation) if typing.get_origin(annotation) is Literal else None


def add_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type[ServiceSettings]) -> None:
    """Add a flag to ``parser`` for every field of ``cls`` that has one (dest: the field's name; default None)."""
    for name, field in cls.model_fields.items():
        flags = _flags(name, field)
        if not flags:
            continue
        envs = env_names(cls, name)
        is_bool = field.annotation in (bool, bool | None)
        value = field.get_default(call_default_factory=True)
        default = _extra(field, "default_text") or ("" if is_bool or value in (None, ()) else
                                                     f"{value:g}" if isinstance(value, float) else value)
        where = "; ".join(part for part in (f"env {', else '.join(envs)}" if envs else "", str(default)) if part)
        text = f"{field.description} ({where})" if where else field.description
        kwargs: dict[str, Any] = {"dest": name, "default": None, "help": text.replace("%", "%%")}
        if is_bool:
            kwargs["action"] = "store_false" if field.default is True or flags[0].startswith("--no-") else "store_true"
        else:
            choices = _choices(field.annotation)
            upper = choices is not None and all(isinstance(c, str) and c.isupper() for c in choices)
            kwargs.update(choices=choices, type=str.upper if upper else None, metavar=_extra(field, "metavar"))
            if typing.get_origin(field.annotation) is tuple:
                kwargs["action"] = "append"
        parser.add_argument(*flags, **kwargs)


def settings_from_namespace(cls: type[S], namespace: argparse.Namespace, environ: Mapping[str, str] | None = None,
                            **values: Any) -> S:
    """Validate the flags given in ``namespace`` over ``environ`` (default ``os.environ``) over the defaults.

    Raises
    ------
    pydantic.ValidationError
        A ``ValueError`` naming the setting, what it expects and what it got.
    """
    environ = {k.upper(): v for k, v in (os.environ if environ is None else environ).items() if v != ""}
    given = {name: getattr(namespace, name) for name in cls.model_fields if getattr(namespace, name, None) is not None}
    if "zenoh" in cls.model_fields and "zenoh" not in values:
        values["zenoh"] = settings_from_namespace(ZenohSettings, namespace, environ).options
    for name in cls.model_fields.keys() - given.keys() - values.keys():
        value = next((environ[env] for env in env_names(cls, name) if env in environ), None)
        if value is not None:
            values[name] = value
    return cls(**given, **values)


def _describe(cls: type[ServiceSettings], error: Mapping[str, Any], given: Mapping[str, Any]) -> str:
    message = error["msg"].removeprefix("Value error, ")
    if not error["loc"]:
        return message
    name = str(error["loc"][0])
    name = next((n for n in cls.model_fields if name in (n, *env_names(cls, n))), name)
    field = cls.model_fields.get(name)
    if field is None:
        return f"{name}: {message}"
    secret = field.annotation in (SecretStr, SecretStr | None) or not field.repr
    got = "" if secret else f", got {error['input']!r}"
    flags = _flags(name, field)
    if name in given and flags:
        return f"argument {'/'.join(flags)}: {message}{got}"
    envs = env_names(cls, name)
    return f"{' or '.join(envs) or name}: {message}{got}"


def parse_settings(cls: type[S], argv: Sequence[str] | None = None, *, prog: str | None = None,
                   description: str | None = None, environ: Mapping[str, str] | None = None) -> S:
    """Parse ``argv`` (default ``sys.argv[1:]``) over ``environ`` (default ``os.environ``) into a validated ``cls``.

    A bad value exits 2 with the usage and a message naming the flag or the variable, what it expects and what it
    got (a secret's value is never shown).
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser, cls)
    if "zenoh" in cls.model_fields:
        add_arguments(parser.add_argument_group("zenoh"), ZenohSettings)
    namespace = parser.parse_args(argv)
    try:
        return settings_from_namespace(cls, namespace, environ)
    except ValidationError as exc:
        failed = ZenohSettings if exc.title == ZenohSettings.__name__ else cls
        given = {k: v for k, v in vars(namespace).items() if v is not None}
        parser.error("; ".join(_describe(failed, e, given) for e in exc.errors()))


def configure_logging(level: str) -> None:
    """The root logger at ``level``, one line per record (:data:`LOG_FORMAT`) on stderr."""
    logging.basicConfig(level=level, format=LOG_FORMAT)


def run_cli(cls: type[S], main: Callable[[S], int], argv: Sequence[str] | None = None, **parse: Any) -> int:
    """Parse the command line (:func:`parse_settings`), configure logging, and return ``main(settings)``."""
    settings = parse_settings(cls, argv, **parse)
    configure_logging(settings.log_level)
    return main(settings)


# ---------------------------------------------------------------------------------------------------------
# Runtime
# ---------------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """SIGINT and SIGTERM set ``stop`` while in the block (main thread only; elsewhere nothing is installed).

    The previous handlers come back on exit. Wait on ``stop`` in timed steps (``while not stop.wait(0.2)``): a
    signal taken by one of zenoh's threads runs the handler only when the main thread wakes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def on_signal(signum: int, _frame: object) -> None:
        logger.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


class ServiceRuntime:
    """One service's run: the stop event (SIGINT/SIGTERM, ``duration_s``), its Zenoh session and its health.

    Parameters
    ----------
    zenoh : ZenohOptions or zenoh.Config, optional
        Opened on entry and closed on exit; None opens no session.
    stop : threading.Event, optional
        Set it to stop the service (a caller running it in a thread, where no signal handler can be installed).
    duration_s : float, optional
        Set ``stop`` after this long, in s.
    close_timeout_s : float, optional
        Longest wait for the session to close; past it :attr:`close_timed_out` is True and the close is left
        to a daemon thread.

    Examples
    --------
    >>> with ServiceRuntime(config.zenoh, stop) as runtime:  # doctest: +SKIP
    ...     runtime.declare_health(keys, SERVICE, loop.health)
    ...     loop.run(runtime.session, runtime.stop)
    """

    def __init__(self, zenoh: ZenohOptions | zenoh.Config | None = None, stop: threading.Event | None = None, *,
                 duration_s: float | None = None, close_timeout_s: float | None = None) -> None:
        self.zenoh = zenoh
        self.stop = threading.Event() if stop is None else stop
        self.duration_s = duration_s
        self.close_timeout_s = close_timeout_s
        self.close_timed_out = False
        self.session: zenoh.Session | None = None
        self._stack = contextlib.ExitStack()
        self._servers: list[tuple[Any, threading.Thread, float]] = []

    def __enter__(self) -> ServiceRuntime:
        with self._stack as stack:
            stack.enter_context(stop_on_signals(self.stop))
            if self.duration_s is not None:
                timer = threading.Timer(self.duration_s, self.stop.set)
                timer.daemon = True
                timer.start()
                stack.callback(timer.cancel)
            if self.zenoh is not None:
                config = self.zenoh if isinstance(self.zenoh, zenoh.Config) else zenoh_config(self.zenoh)
                self.session = zenoh.open(config)
                stack.callback(self._close)
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stack.close()

    def declare_health(self, keys: Keys, service: str, health_fn: Callable[[], Health]) -> HealthHandle:
        """The service's liveliness token and health queryable (:func:`~teleassist.transport.declare_health`),
        undeclared on exit."""
        if self.session is None:
            raise RuntimeError("ServiceRuntime has no Zenoh session: give it the zenoh options")
        return self._stack.enter_context(declare_health(self.session, keys, service, health_fn))

    def serve_http(self, server: Any, name: str, start_timeout_s: float = 10.0,
                   stop_timeout_s: float = 10.0) -> threading.Thread | None:
        """Run ``server`` (a ``uvicorn.Server``) on a thread of its own, stopped by :meth:`stop_http` or on exit.

        On its own thread uvicorn installs no signal handlers: SIGINT and SIGTERM stay the runtime's. Returns the
        thread once the server listens, or None if it did not within ``start_timeout_s`` (e.g. the port is taken).
        """
        thread = threading.Thread(target=server.run, name=name, daemon=True)
        thread.start()
        if not self._servers:
            self._stack.callback(self.stop_http)
        self._servers.append((server, thread, stop_timeout_s))
        with contextlib.suppress(TimeoutError):
            poll_until(lambda: server.started or not thread.is_alive(), start_timeout_s, name)
        return thread if server.started else None

    def stop_http(self) -> None:
        """Ask the servers of :meth:`serve_http` to exit and wait for them, each up to its ``stop_timeout_s``."""
        servers, self._servers = self._servers, []
        for server, _, _ in servers:
            server.should_exit = True
        for _, thread, timeout_s in servers:
            thread.join(timeout_s)

    def wait(self, step_s: float = 0.2) -> None:
        """Wait until :attr:`stop` is set, in ``step_s`` steps (so that a signal's handler gets to run)."""
        while not self.stop.wait(step_s):
            pass

    def _close(self) -> None:
        session, self.session = self.session, None
        if session is None:
            return
        if self.close_timeout_s is None:
            session.close()
            return
        closer = threading.Thread(target=session.close, name="session-close", daemon=True)
        closer.start()
        closer.join(self.close_timeout_s)
        self.close_timed_out = closer.is_alive()

