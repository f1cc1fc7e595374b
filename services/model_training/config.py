"""Settings of the model-training service: one pydantic-settings class, validated at start-up.

Every setting falls back to ``TELEASSIST_<NAME>``; the API token comes from the environment or a file, never the
command line, and a weak or well-known one is refused (docs/rest.md).
"""

from __future__ import annotations

import logging
import re
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from teleassist.http_server import HttpLimits
from teleassist.keys import DEFAULT_NAMESPACE, DEFAULT_PREFIX, Keys
from teleassist.model_file import MODEL_ID_PATTERN
from teleassist.paths import default_demonstrations_dir, default_models_dir
from teleassist.transport import ZenohOptions

__all__ = [
    "DEFAULT_MAX_BODY_SIZE",
    "KNOWN_DEFAULT_TOKENS",
    "LOG_LEVELS",
    "MIN_TOKEN_LENGTH",
    "SERVICE",
    "Config",
    "Settings",
    "check_api_token",
]

#: Service name, as in its liveliness and health keys.
SERVICE = "model-training"

#: Largest accepted HTTP request body, in bytes (32 MiB: a demonstration of ~100 000 pose samples as JSON).
DEFAULT_MAX_BODY_SIZE = 32 * 2**20

MIN_TOKEN_LENGTH = 16

#: Placeholders refused as API tokens (compared on lower-case letters and digits only, also when repeated:
#: "changeme-changeme" is refused like "changeme").
KNOWN_DEFAULT_TOKENS: frozenset[str] = frozenset(
    {
        "changeme", "changethis", "changeit", "secret", "password", "passwd", "token", "apitoken", "admin",
        "default", "test", "testing", "example", "teleassist", "letmein", "qwerty", "replaceme", "yoursecret",
        "yourtoken", "mysecret", "mytoken", "supersecret", "secrettoken", "insecure", "dev", "development",
        "0123456789", "1234567890", "12345678", "123456", "abcdef", "abc123",
    }
)

LOG_LEVELS: tuple[str, ...] = ("DEBUG", "INFO", "WARNING", "ERROR")

logger = logging.getLogger(__name__)

_TOKEN_CHARS = re.compile(r"[\x21-\x7e]+")  # visible ASCII: what an HTTP header carries unchanged


def check_api_token(token: str) -> str:
    """Return ``token`` if it is fit to guard the API, else raise ``ValueError`` saying why.

    Parameters
    ----------
    token : str
        The bearer token, surrounding whitespace already removed.

    Raises
    ------
    ValueError
        If it is shorter than :data:`MIN_TOKEN_LENGTH`, holds characters other than visible ASCII, is one
        character repeated, or is (a repetition of) a :data:`KNOWN_DEFAULT_TOKENS` placeholder.
    """
    advice = "generate one with: python -c 'import secrets; print(secrets.token_urlsafe(32))'"
    if len(token) < MIN_TOKEN_LENGTH:
        raise ValueError(f"the API token has {len(token)} characters, fewer than {MIN_TOKEN_LENGTH}; {advice}")
    if not _TOKEN_CHARS.fullmatch(token):
        raise ValueError(f"the API token must be visible ASCII characters without spaces; {advice}")
    if len(set(token)) == 1:
        raise ValueError(f"the API token is one character repeated; {advice}")
    letters = re.sub(r"[^a-z0-9]", "", token.lower())
    for word in KNOWN_DEFAULT_TOKENS:
        if letters and len(letters) % len(word) == 0 and letters == word * (len(letters) // len(word)):
            raise ValueError(f"the API token is a well-known placeholder ({word!r}); {advice}")
    return token


class Settings(BaseSettings):
    """Validated settings of the model-training service (environment prefix ``TELEASSIST_``).

    Attributes
    ----------
    namespace : str
        Robot namespace of this service's health keys and of ``default_active_model``.
    prefix : str
        Root of every key expression.
    host : str
        Address the HTTP server binds (127.0.0.1: this machine only).
    port : int
        HTTP port (0: any free port).
    models_dir : Path
        Task models, ``<models_dir>/<model_id>/v<version>.json``, and the active mapping ``active.json``; by
        default ``teleassist.paths.default_models_dir()``, where the shipped models are installed when it is new.
    data_dir : Path
        Uploaded demonstrations, ``<data_dir>/<id>.json``, and the training-job records,
        ``<data_dir>/training-jobs/<job id>.json``; by default ``teleassist.paths.default_demonstrations_dir()``
        (``$TELEASSIST_DATA_DIR`` is the root of both defaults, not this setting).
    default_active_model : str or None
        Model made active in ``namespace`` at start-up (latest version) when none is recorded there.
    api_token : SecretStr
        Bearer token of the mutating endpoints (from ``TELEASSIST_API_TOKEN`` or ``api_token_file``).
    api_token_file : Path or None
        File holding the token (surrounding whitespace is ignored).
    api_read_token : SecretStr or None
        Bearer token that reads but changes nothing (``TELEASSIST_API_READ_TOKEN`` or ``api_read_token_file``);
        None: reads take the API token.
    api_read_token_file : Path or None
        File holding the read-only token.
    max_body_size : int
        Largest accepted request body, in bytes; larger ones get 413.
    header_timeout_s : float
        A request's line and headers must arrive within this time, in s, else the connection is closed.
    keep_alive_timeout_s : float
        An idle kept-alive connection is closed after this time, in s.
    max_queued_jobs : int
        Training jobs waiting at most; more get 503.
    max_training_samples : int
        Largest total number of samples of the demonstrations of one training job.
    log_level : str
    duration_s : float or None
        Run for this long, in s, then exit; None: until SIGINT or SIGTERM.
    """

    # hide_input_in_errors: a validation error must never print the token.
    model_config = SettingsConfigDict(
        env_prefix="TELEASSIST_", extra="forbid", frozen=True, hide_input_in_errors=True
    )

    namespace: str = DEFAULT_NAMESPACE
    prefix: str = DEFAULT_PREFIX
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    models_dir: Path = Field(default_factory=default_models_dir)
    data_dir: Path = Field(default_factory=default_demonstrations_dir)
    default_active_model: str | None = None
    api_token: SecretStr | None = None
    api_token_file: Path | None = None
    api_read_token: SecretStr | None = None
    api_read_token_file: Path | None = None
    max_body_size: Annotated[int, Field(ge=1024, le=2**31)] = DEFAULT_MAX_BODY_SIZE
    header_timeout_s: Annotated[float, Field(gt=0.0, lt=3600.0)] = HttpLimits.header_timeout_s
    keep_alive_timeout_s: Annotated[float, Field(gt=0.0, lt=3600.0)] = HttpLimits.keep_alive_timeout_s
    max_queued_jobs: Annotated[int, Field(ge=1, le=1024)] = 16
    max_training_samples: Annotated[int, Field(ge=2, le=10_000_000)] = 1_000_000
    log_level: str = "INFO"
    duration_s: Annotated[float, Field(gt=0.0, allow_inf_nan=False)] | None = None

    @classmethod
    def settings_customise_sources(
        cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource, dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[Callable[[], dict[str, Any]], ...]:
        """The environment without ``TELEASSIST_DATA_DIR``: in teleassist.paths it names the root of the stores."""

        def environment() -> dict[str, Any]:
            return {name: value for name, value in env_settings().items() if name != "data_dir"}

        return init_settings, environment, dotenv_settings, file_secret_settings

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str) -> str:
        Keys(value)  # raises ValueError naming the problem
        return value

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, value: str) -> str:
        Keys(prefix=value)
        return value

    @field_validator("default_active_model")
    @classmethod
    def _default_active_model(cls, value: str | None) -> str | None:
        if value in (None, ""):
            return None
        if not MODEL_ID_PATTERN.fullmatch(value) or value.startswith("."):
            raise ValueError(
                f"{value!r} is not a model id: use 1 to 64 letters, digits, '_', '.' or '-', not starting with '.'"
            )
        return value

    @field_validator("log_level")
    @classmethod
    def _log_level(cls, value: str) -> str:
        level = value.upper()
        if level not in LOG_LEVELS:
            raise ValueError(f"expected one of {', '.join(LOG_LEVELS)}, got {value!r}")
        return level

    @model_validator(mode="after")
    def _token(self) -> Settings:
        token = _resolve_token(self.api_token, self.api_token_file, "api_token", "TELEASSIST_API_TOKEN")
        if token is None:
            raise ValueError(
                "api_token: no API token; set TELEASSIST_API_TOKEN or name a file holding it with "
                "TELEASSIST_API_TOKEN_FILE (--api-token-file); the endpoints need one"
            )
        read = _resolve_token(self.api_read_token, self.api_read_token_file, "api_read_token",
                              "TELEASSIST_API_READ_TOKEN")
        if read is not None and secrets.compare_digest(read.encode("ascii"), token.encode("ascii")):
            raise ValueError("api_read_token: the read-only token equals the API token; give it its own value, or "
                             "leave TELEASSIST_API_READ_TOKEN unset")
        # frozen model: set the resolved tokens through the object's dict
        object.__setattr__(self, "api_token", SecretStr(token))
        object.__setattr__(self, "api_read_token", None if read is None else SecretStr(read))
        return self

    @property
    def token_bytes(self) -> bytes:
        """The API token as bytes, for :func:`secrets.compare_digest`."""
        if self.api_token is None:  # cannot happen: the validator sets it or fails
            raise RuntimeError("Settings.api_token is unset")
        return self.api_token.get_secret_value().encode("ascii")

    @property
    def read_token_bytes(self) -> bytes | None:
        """The read-only token as bytes, or None when reads take the API token only."""
        return None if self.api_read_token is None else self.api_read_token.get_secret_value().encode("ascii")

    @property
    def http_limits(self) -> HttpLimits:
        """What the HTTP server accepts from its clients."""
        return HttpLimits(header_timeout_s=self.header_timeout_s, keep_alive_timeout_s=self.keep_alive_timeout_s)

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace, self.prefix)


def _resolve_token(value: SecretStr | None, file: Path | None, name: str, env: str) -> str | None:
    """The token given as ``value`` or in ``file`` (not both), checked by :func:`check_api_token`; None if neither."""
    if value is not None and file is not None:
        raise ValueError(f"{name}: set {env} or {env}_FILE, not both")
    if file is not None:
        try:
            text = file.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{name}_file: cannot read {str(file)!r}: {exc}") from None
        token, source = text.strip(), f"the file {str(file)!r}"
    elif value is not None:
        token, source = value.get_secret_value().strip(), env
    else:
        return None
    try:
        check_api_token(token)
    except ValueError as exc:
        message = str(exc).replace("the API token", "the read-only token") if name == "api_read_token" else str(exc)
        raise ValueError(f"{name} from {source}: {message}") from None
    return token


@dataclass(frozen=True)
class Config:
    """Everything :func:`services.model_training.service.main` needs.

    Attributes
    ----------
    settings : Settings
        REST, storage and auth settings.
    zenoh : ZenohOptions
        How to join the Zenoh network.
    """

    settings: Settings
    zenoh: ZenohOptions
