"""Settings shared by every service: Zenoh endpoints and the namespace.

Each service defines its own ``BaseSettings`` subclass with its own env prefix
(``EAMP_WORLD_``, ...) and embeds :class:`ZenohSettings`, which reads ``EAMP_ZENOH__*``.
Nothing is read at import time: settings are built at the entry point.
"""

from __future__ import annotations

import difflib
import json
import os
import re
import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    AliasChoices,
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from pydantic_settings import SettingsError as PydanticSettingsError

if TYPE_CHECKING:
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
_LOG_ALIASES = {"WARN": "WARNING", "FATAL": "CRITICAL"}


def _log_level(v: str) -> str:
    """A level logging knows, in capitals: a typo is refused when the settings load, not
    raised by ``setLevel`` after the service has started."""
    level = v.strip().upper()
    level = _LOG_ALIASES.get(level, level)
    if level not in (*LOG_LEVELS, "NOTSET"):
        raise ValueError(f"{v!r} is no log level; one of {', '.join(LOG_LEVELS)}")
    return level


LogLevel = Annotated[str, AfterValidator(_log_level)]


def csv_list(v: object) -> object:
    """A list setting from the environment: ``a,b`` or a JSON list; ``""`` is the empty list.

    Use as a ``mode="before"`` field validator on an ``Annotated[list[...], NoDecode]`` field
    (``NoDecode`` stops pydantic-settings from insisting on JSON); other values pass through.
    """
    if isinstance(v, str):
        s = v.strip()
        if s.startswith("["):
            try:
                return json.loads(s)
            except json.JSONDecodeError as exc:
                raise ValueError(f"not a JSON list ({exc}); or give a,b without brackets") from None
        return [p.strip() for p in s.split(",") if p.strip()]
    return v


class ZenohSettings(BaseModel):
    """How a process joins the bus. Defaults are safe for one machine: loopback, no multicast.

    Services are Zenoh *clients* of one router (``eamp router`` locally, the ``eclipse/zenoh``
    container under docker-compose): peers without listeners cannot reach each other when
    multicast scouting is off, and a router is what compose runs anyway.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = "client"
    # a JSON list or comma-separated endpoints: one bare endpoint is the common case
    connect: Annotated[list[str], NoDecode] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    listen: Annotated[list[str], NoDecode] = Field(default_factory=list)
    multicast: bool = False
    namespace: str = "eamp/robot0"
    # how long a service keeps trying to reach a router before it gives up (exit 2); a
    # container stack whose router starts alongside it gives it longer
    join_timeout_s: float = Field(5.0, gt=0)

    _lists = field_validator("connect", "listen", mode="before")(csv_list)

    def to_config(self) -> zenoh.Config:
        """Build a ``zenoh.Config``; imported lazily so pure modules never import zenoh."""
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        return conf


class BusSettings(BaseSettings):
    """The bus part alone, for tools (bench, eamp up) that need no service settings."""

    model_config = SettingsConfigDict(env_prefix="EAMP_", env_nested_delimiter="__", extra="ignore")

    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    # checked where it is used (ServiceSettings): a service's --log-level wins over a bad
    # EAMP_LOG_LEVEL, and this class also builds the bus default of every service
    log_level: str = "INFO"


class ServiceSettings(BaseSettings):
    """Base of every service's settings; subclasses set their own ``env_prefix``.

    The Zenoh block is always read from ``EAMP_ZENOH__*`` (e.g. ``EAMP_ZENOH__CONNECT``
    as a JSON list), whatever the service's prefix, so one environment configures the stack.
    """

    model_config = SettingsConfigDict(
        env_prefix="EAMP_", env_nested_delimiter="__", extra="ignore", allow_inf_nan=False
    )

    zenoh: ZenohSettings = Field(default_factory=lambda: BusSettings().zenoh)
    log_level: LogLevel = Field(
        default_factory=lambda: BusSettings().log_level, validate_default=True
    )

    @model_validator(mode="before")
    @classmethod
    def _bus_only_from_eamp_zenoh(cls, data: Any) -> Any:
        # pydantic-settings would read EAMP_<SERVICE>_ZENOH__X as a whole new zenoh block,
        # silently dropping EAMP_ZENOH__* (the namespace among them): refuse it instead
        prefix = str(cls.model_config.get("env_prefix", "")).upper()
        block = f"{prefix}ZENOH"
        stray = sorted(
            k for k in os.environ if k.upper() == block or k.upper().startswith(f"{block}__")
        )
        if prefix != "EAMP_" and stray:
            raise ValueError(
                f"{', '.join(stray)}: the bus is set by EAMP_ZENOH__* only, one block for "
                "every service (docs/protocol.md)"
            )
        return data


S = TypeVar("S", bound=BaseSettings)


class SettingsError(ValueError):
    """A setting (option or environment variable) has a bad value; the message names it."""


# a name part ending in one of these (API_KEY, APIKEY, EAMP_API_TOKEN, ...) names a secret;
# "tokens" does not: MAX_TOKENS is a limit that changes results and is recorded
SECRET_WORDS = (
    *("key", "keys", "token", "secret", "secrets"),
    *("password", "passwd", "credential", "credentials"),
)
_NAME_PARTS = re.compile(r"[^a-z0-9]+")
# from a scheme to the last "@" of one value: everything a URL's userinfo may hold
_URL_USERINFO = re.compile(r"(?P<scheme>\b[a-zA-Z][a-zA-Z0-9+.-]*://).*@")


def is_secret_name(name: str) -> bool:
    """A setting (field or variable name) whose value must never be echoed or recorded."""
    return any(p.endswith(SECRET_WORDS) for p in _NAME_PARTS.split(name.lower()) if p)


def mask_url_credentials(value: str) -> str:
    """One value (a URL, not a text holding several) with everything between its scheme
    and its last ``@`` written ``***``: the ``user:password`` of a URL, whatever it holds."""
    return _URL_USERINFO.sub(r"\g<scheme>***@", value)


def recordable(value: str) -> str:
    """A setting's value as a result may record it: a URL's credentials masked, and in a JSON
    block (``EAMP_STRATEGY_TEACHER='{"api_key": ...}'``) every secret-named field's value and
    the credentials of each URL in it (the block is parsed first, so nothing spans fields)."""
    if value.lstrip().startswith(("{", "[")):
        try:
            block = json.loads(value)
        except ValueError:
            pass
        else:
            masked = _mask_secrets(block)
            return json.dumps(masked) if masked != block else value
    return mask_url_credentials(value)


def _mask_secrets(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {
            k: "***" if is_secret_name(k) and v not in (None, "") else _mask_secrets(v)
            for k, v in obj.items()
        }
    if isinstance(obj, list):
        return [_mask_secrets(v) for v in obj]
    return mask_url_credentials(obj) if isinstance(obj, str) else obj


def clean_key(value: Any) -> Any:
    """An API key or token as one word (a ``mode="before"`` validator of a ``SecretStr``):
    surrounding whitespace is dropped, since a key read from a file keeps its newline; one
    with whitespace or control characters inside is refused, and so is one of whitespace
    only (a blank token must not read as "no token", which turns the check off). HTTP
    refuses such a header, and the error it raises would print the key."""
    raw = value.get_secret_value() if isinstance(value, SecretStr) else value
    if not isinstance(raw, str):
        return value
    word = raw.strip()
    if raw and not word:
        raise ValueError("is blank (whitespace only): leave it unset or give the key")
    if any(c.isspace() or not c.isprintable() for c in word):
        raise ValueError("has whitespace or a control character inside: a key is one word")
    return word


def no_url_credentials(url: str) -> str:
    """Refuse an ``@`` in an endpoint URL (``user:password@``): every error and log line names
    the URL, so they would be printed; a key goes in the API-key setting, sent as a header.
    Call it before anything parses the URL, whose errors would quote it."""
    if mask_url_credentials(url) != url:
        raise ValueError(
            "has an '@' in it, as credentials (user:password@) have, which every error and log "
            "line would print: give the key in the API-key setting (sent as a header) instead"
        )
    return url


def unknown_settings(
    cls: type[BaseSettings], environ: Mapping[str, str] | None = None
) -> list[tuple[str, str | None]]:
    """Environment variables with ``cls``'s own prefix that name none of its settings (a typo,
    which pydantic-settings ignores), each with the closest setting name or None. A class
    lists the variables of its prefix that something else reads in ``EXTRA_ENV``."""
    environ = os.environ if environ is None else environ
    out: list[tuple[str, str | None]] = []
    if "zenoh" in cls.model_fields:  # EAMP_ZENOH_CONNECT: one underscore short of the block
        for var in sorted(environ):
            up = var.upper()
            if up.startswith("EAMP_ZENOH_") and not up.startswith("EAMP_ZENOH__"):
                out.append((var, "EAMP_ZENOH__" + up.removeprefix("EAMP_ZENOH_")))
    prefix = str(cls.model_config.get("env_prefix", "")).upper()
    if prefix in ("", "EAMP_"):  # the shared prefix: every service's variables start with it
        return out
    names = {v.upper() for v in getattr(cls, "EXTRA_ENV", ())}
    for name, field in cls.model_fields.items():
        names.add(prefix + name.upper())
        alias = field.validation_alias
        for choice in alias.choices if isinstance(alias, AliasChoices) else [alias]:
            if isinstance(choice, str):
                names.add(choice.upper())
    for var in sorted(environ):
        head = var.upper().split("__")[0]
        if head.startswith(prefix) and head not in names:
            close = difflib.get_close_matches(head, sorted(names), n=1)
            out.append((var, close[0] if close else None))
    return out


def build_settings(cls: type[S], *, strict: bool = False, **overrides: Any) -> S:
    """``cls`` from the environment plus ``overrides`` (command-line options win).

    An override that is ``None`` is an option not given: the environment or default stays.
    A variable of the prefix that names no setting (a typo, which pydantic-settings ignores)
    is warned about; with ``strict`` (``--check``, which is for finding it) it is an error,
    raised before anything else is validated or loaded.

    A bad value raises :class:`SettingsError` naming each field and its environment variable,
    so an entry point can print one clear line instead of a traceback.
    """
    unknown = [
        f"{var} is not a {cls.__name__} setting" + (f" (did you mean {close}?)" if close else "")
        for var, close in unknown_settings(cls)
    ]
    if unknown and strict:
        raise SettingsError("; ".join(unknown))
    for line in unknown:
        print(f"warning: {line}; ignored", file=sys.stderr)
    try:
        return cls(**{k: v for k, v in overrides.items() if v is not None})
    except PydanticSettingsError as exc:  # a dict or list setting whose JSON does not parse
        field = re.search(r'field "([^"]+)"', str(exc))
        if field is None:
            raise SettingsError(f"bad {cls.__name__}: {exc}") from None
        env = str(cls.model_config.get("env_prefix", "")) + field.group(1).upper()
        raise SettingsError(
            f"bad {cls.__name__}: {field.group(1)} ({env}): not valid JSON (a setting of this "
            "type is given as JSON)"
        ) from None
    except ValidationError as exc:
        prefix = str(cls.model_config.get("env_prefix", ""))
        problems = []
        for err in exc.errors(include_url=False):
            loc = [str(p) for p in err["loc"]]
            if not loc:  # a check across fields: its message names them
                problems.append(err["msg"])
                continue
            env = ("EAMP_" if loc[0] == "zenoh" else prefix) + "__".join(loc).upper()
            if loc == ["log_level"] and prefix != "EAMP_":  # the service's, or the stack's
                env += " or EAMP_LOG_LEVEL"
            if len(loc) == 1 and loc[0].startswith("EAMP_"):  # a field read by its alias
                env = loc[0]
            secret = any(is_secret_name(p) for p in loc)
            # never echo a secret: nor an unknown field's value (a mistyped key's name)
            shown = "input" in err and not secret and not isinstance(err["input"], dict)
            shown = shown and err["type"] != "extra_forbidden"
            value = err.get("input")
            value = mask_url_credentials(value) if isinstance(value, str) else value
            got = f" (got {value!r})" if shown else ""
            problems.append(f"{'.'.join(loc)} ({env}): {err['msg']}{got}")
        raise SettingsError(f"bad {cls.__name__}: " + "; ".join(problems)) from None


def settings_or_exit(cls: type[S], *, strict: bool = False, **overrides: Any) -> S:
    """:func:`build_settings` for a service entry point: a bad value prints one ``error:``
    line on stderr and exits with status 2 (no traceback)."""
    try:
        return build_settings(cls, strict=strict, **overrides)
    except SettingsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def print_checked(service: str, settings: BaseSettings, **extra: Any) -> None:
    """``--check``: the settings a service would run with, as one JSON line on stdout (secrets
    hidden: every secret-named field, at any depth, and a URL's credentials), after everything
    it checks before joining the bus has passed (``extra``: what it loaded, by name).

    The settings come from ``build_settings(..., strict=True)``, so a misspelt variable has
    already failed the check (status 2) before anything was loaded.
    """
    dump = _mask_secrets(settings.model_dump(mode="json"))
    out = {"service": service, "ok": True, "settings": dump, **_mask_secrets(extra)}
    print(json.dumps(out, sort_keys=True))
