"""Settings of the model-training service: one :class:`~teleassist.service_kit.ServiceSettings`, validated at start-up.

Every setting has its flag and its ``TELEASSIST_<NAME>`` variable; the API tokens come from the environment or a
file, never the command line, and a weak or well-known one is refused (docs/rest.md).
"""

from __future__ import annotations

import re
import secrets
from pathlib import Path

from pydantic import Field, SecretStr, field_validator, model_validator

from teleassist.http_server import HttpLimits
from teleassist.keys import DEFAULT_NAMESPACE, DEFAULT_PREFIX, Keys
from teleassist.model_file import MODEL_ID_PATTERN
from teleassist.paths import DATA_DIR_ENV, default_demonstrations_dir, default_models_dir
from teleassist.service_kit import ServiceSettings, setting
from teleassist.transport import ZenohOptions

__all__ = ["KNOWN_DEFAULT_TOKENS", "MIN_TOKEN_LENGTH", "SERVICE", "Config", "Settings", "check_api_token"]

#: Service name, as in its liveliness and health keys.
SERVICE = "model-training"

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

_TOKEN_CHARS = re.compile(r"[\x21-\x7e]+")  # visible ASCII: what an HTTP header carries unchanged
_SECONDS = {"gt": 0.0, "lt": 3600.0, "metavar": "S"}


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


class Settings(ServiceSettings):
    """Settings of the model-training service: ``python -m teleassist_services.model_training --help`` lists them.

    ``models_dir`` holds ``<model_id>/v<version>.json`` and ``active.json`` (the shipped models are installed into a
    new one); ``data_dir`` the demonstrations, ``<id>.json``, and the job records, ``training-jobs/<job id>.json``.
    ``$TELEASSIST_DATA_DIR`` is the root of both defaults (:mod:`teleassist.paths`), not ``data_dir`` itself. The
    tokens are never shown by ``repr`` nor in errors.
    """

    namespace: str = setting(DEFAULT_NAMESPACE, "robot namespace of the health keys and of --default-active-model")
    prefix: str = setting(DEFAULT_PREFIX, "root of every key expression")
    zenoh: ZenohOptions = Field(default_factory=ZenohOptions)
    host: str = setting("127.0.0.1", "HTTP bind address")
    port: int = setting(8000, "HTTP port (0: any free port)", ge=0, le=65535)
    models_dir: Path = setting(help="task models and active.json; the shipped models are installed into a new one",
                               default_factory=default_models_dir, metavar="DIR")
    data_dir: Path = setting(help=f"uploaded demonstrations and training-job records (env {DATA_DIR_ENV} moves "
                             "both defaults)", default_factory=default_demonstrations_dir, env=False, metavar="DIR")
    default_active_model: str | None = setting(
        None, "make this model (latest version) active in --namespace at start-up if none is recorded",
        metavar="MODEL_ID")
    api_token: SecretStr | None = setting(None, flag=False)
    api_token_file: Path | None = setting(None, "file holding the API token (or set TELEASSIST_API_TOKEN)",
                                          metavar="FILE")
    api_read_token: SecretStr | None = setting(None, flag=False)
    api_read_token_file: Path | None = setting(None, flag=False)
    max_body_size: int = setting(32 * 2**20, "largest request body, in bytes; larger ones get 413", ge=1024,
                                 le=2**31, metavar="BYTES")
    header_timeout_s: float = setting(HttpLimits.header_timeout_s, "a request's headers must arrive within this "
                                      "time, in s, else the connection is closed", **_SECONDS)
    keep_alive_timeout_s: float = setting(HttpLimits.keep_alive_timeout_s, "idle kept-alive connections are closed "
                                          "after this time, in s", **_SECONDS)
    max_queued_jobs: int = setting(16, "training jobs waiting at most; more get 503", ge=1, le=1024)
    max_training_samples: int = setting(1_000_000, "largest total number of samples of one training job's "
                                        "demonstrations", ge=2, le=10_000_000)
    duration_s: float | None = setting(None, "run this long, in s, then exit 0", default_text="until SIGINT/SIGTERM",
                                       gt=0.0, allow_inf_nan=False)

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


def Config(settings: Settings, zenoh: ZenohOptions) -> Settings:  # noqa: N802 (the former two-part config's name)
    """``settings`` joining the Zenoh network by ``zenoh``: what
    :func:`~teleassist_services.model_training.service.main` takes."""
    return settings.model_copy(update={"zenoh": zenoh})
