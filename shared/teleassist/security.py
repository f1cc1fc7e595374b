"""Who may say what on Zenoh: the access-control list of the router, built from :mod:`teleassist.keys`.

:func:`grants` lists the keys each subject may use (the router denies the rest), :func:`acl_config` and
:func:`router_config` turn them into the router's configuration (pure: dictionaries in, dictionaries out). The
table and the threat model are in docs/security.md.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from teleassist.keys import SERVICES, Keys, active_model_any, validate_chunk

__all__ = [
    "BRIDGE",
    "LAUNCHER",
    "OPERATOR_ROUTER",
    "RECORDER",
    "ROBOT_ROUTER",
    "ROBOT_ROUTER_ZID",
    "SUBJECTS",
    "Grants",
    "acl_config",
    "acl_table",
    "grants",
    "router_config",
    "site_tables",
    "union",
]

#: The launcher's subject (``teleassist up``, ``teleassist demo``): it only watches liveliness and health.
LAUNCHER = "launcher"
#: The demo's recorder: it reads every stream; it also moves the task frames (the experimenter's hand).
RECORDER = "demo-recorder"
#: The ROS 2 bridge (services/ros2_bridge): teleassist's keys and, in its ROS domain, ROS 2's.
BRIDGE = "ros2-bridge"
#: Every subject of the ACL, in the order of :func:`acl_table`.
SUBJECTS: tuple[str, ...] = (*SERVICES, LAUNCHER, RECORDER, BRIDGE)
#: Two sites (docs/sites.md): the operator's router logs in to the robot's as this subject ...
OPERATOR_ROUTER = "operator-router"
#: ... and admits the robot's router, which it connects to (so which presents no login), by its Zenoh id.
ROBOT_ROUTER = "robot-router"
ROBOT_ROUTER_ZID = "7e1ea551"


@dataclass(frozen=True)
class Grants:
    """The key expressions one subject may use, by kind of operation.

    Parameters
    ----------
    put : tuple of str
        Keys it may put on (and learn the subscribers of).
    subscribe : tuple of str
        Key expressions it may subscribe to (and receive puts on).
    query : tuple of str
        Key expressions it may query (and receive replies from).
    serve : tuple of str
        Key expressions it may declare a queryable on (and receive queries and reply on).
    token : tuple of str
        Liveliness tokens it may declare.
    watch : tuple of str
        Liveliness key expressions it may subscribe to or query.
    queried : tuple of str
        Key expressions of the queries it may receive on its queryables, when a querier asks with a wildcard
        (a query for ``health/*`` is not *included* in ``health/arm-simulation``, which is what the router checks).
    """

    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()
    queried: tuple[str, ...] = ()


#: Grant kind -> [(Zenoh ACL messages, flows)]: a put is checked where it enters the router (ingress, from the
#: publisher) and where it leaves (egress, to each subscriber); declarations likewise.
_MESSAGES: dict[str, list[tuple[list[str], list[str]]]] = {
    "put": [(["put"], ["ingress"]), (["declare_subscriber"], ["egress"])],
    "subscribe": [(["declare_subscriber"], ["ingress"]), (["put"], ["egress"])],
    "query": [(["query"], ["ingress"]), (["reply", "declare_queryable"], ["egress"])],
    "serve": [(["declare_queryable", "reply"], ["ingress"]), (["query"], ["egress"])],
    "queried": [(["query"], ["egress"])],
    "token": [(["liveliness_token"], ["ingress"])],
    "watch": [(["declare_liveliness_subscriber", "liveliness_query"], ["ingress"]), (["liveliness_token"], ["egress"])],
}


def grants(keys: Keys, ros_domain_id: int = 0) -> dict[str, Grants]:
    """What each subject may do in the namespace of ``keys`` (and ROS domain): one entry per :data:`SUBJECTS`.

    ============================  ==========================================================================
    subject                       puts
    ============================  ==========================================================================
    operator-console              operator commands, arm mode switches (the operator's hold / free / track)
    assistance-fusion             references, fusion status
    arm-simulation                arm states, task frames
    model-training                active-model announcements (every namespace), replies to active-model queries
    launcher                      nothing (liveliness and health queries only)
    demo-recorder                 frame commands (moves the task surface between demonstrations)
    ros2-bridge                   operator commands, arm states and task frames (a real robot's, from ROS);
                                  every ROS topic and graph token of domain ``ros_domain_id``
    ============================  ==========================================================================

    Every service also declares its own liveliness token and health queryable, and nothing else's.
    """
    streams = (keys.arm_state, keys.task_frames, keys.reference, keys.fusion_status)
    own = {s: {"token": (keys.alive(s),), "serve": (keys.health(s),), "queried": (keys.health_any,)} for s in SERVICES}
    table = {
        "operator-console": Grants(
            put=(keys.operator_command, keys.arm_mode), subscribe=streams, watch=(keys.alive_any,),
            **own["operator-console"],
        ),
        "assistance-fusion": Grants(
            put=(keys.reference, keys.fusion_status),
            subscribe=(keys.operator_command, keys.arm_state, keys.task_frames, keys.active_model),
            query=(keys.active_model,), **own["assistance-fusion"],
        ),
        "arm-simulation": Grants(
            put=(keys.arm_state, keys.task_frames), subscribe=(keys.reference, keys.arm_mode, keys.frame_command),
            **own["arm-simulation"],
        ),
        "model-training": Grants(
            put=(active_model_any(keys.prefix),), token=own["model-training"]["token"],
            serve=(active_model_any(keys.prefix), *own["model-training"]["serve"]),
            queried=own["model-training"]["queried"],
        ),
        LAUNCHER: Grants(watch=(keys.alive_any,), query=(keys.health_any,)),
        RECORDER: Grants(
            put=(keys.frame_command,), subscribe=(keys.operator_command, *streams), watch=(keys.alive_any,),
            query=(keys.health_any,),
        ),
        BRIDGE: Grants(
            put=(keys.operator_command, keys.arm_state, keys.task_frames, f"{ros_domain_id}/**"),
            subscribe=(keys.reference, keys.arm_state, f"{ros_domain_id}/**"),
            token=(keys.alive(BRIDGE), f"@ros2_lv/{ros_domain_id}/**"), serve=(keys.health(BRIDGE),),
            queried=(keys.health_any,),
        ),
    }
    return {subject: table[subject] for subject in SUBJECTS}


def union(items: Iterable[Grants]) -> Grants:
    """The grants of a subject that may do what each of ``items`` may (a router carrying their traffic)."""
    items = list(items)
    return Grants(**{f.name: tuple(dict.fromkeys(k for g in items for k in getattr(g, f.name)))
                     for f in fields(Grants)})


def site_tables(keys: Keys, operator_site: Sequence[str]) -> tuple[dict[str, Grants], dict[str, Grants]]:
    """The ACL tables of the robot's router and of the operator's, for the services ``operator_site`` at the latter.

    The robot's router admits every subject and :data:`OPERATOR_ROUTER`, which may do what the operator site's
    services may; the operator's router admits those services, the launcher and :data:`ROBOT_ROUTER`, which may do
    what the other services may.
    """
    table = grants(keys)
    robot = {**table, OPERATOR_ROUTER: union(table[s] for s in operator_site)}
    operator = {**{s: table[s] for s in (*operator_site, LAUNCHER)},
                ROBOT_ROUTER: union(table[s] for s in SERVICES if s not in operator_site)}
    return robot, operator


def acl_config(
    keys: Keys, subject_kind: str = "usernames", subjects: Mapping[str, str] | None = None,
    table: Mapping[str, Grants] | None = None, zids: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, each subject allowed only its grants.

    Parameters
    ----------
    keys : Keys
        The namespace (and prefix) whose keys are granted.
    subject_kind : {"usernames", "cert_common_names"}, default="usernames"
        How the router recognises a subject: by its user/password login, or by the common name of its TLS
        client certificate (mutual TLS).
    subjects : mapping of str to str, optional
        Subject -> the username or common name it presents (default: the subject's own name, as
        ``teleassist certs`` issues them).
    table : mapping of str to Grants, optional
        The grants (default :func:`grants` of ``keys``).
    zids : mapping of str to str, optional
        Subject -> the Zenoh id it is recognised by instead (a router this one connects to presents no login).

    Returns
    -------
    access_control : dict
        ``{"enabled": True, "default_permission": "deny", "rules": [...], "subjects": [...], "policies": [...]}``.

    Raises
    ------
    ValueError
        If ``subject_kind`` is unknown or a subject name is not a plain chunk.
    """
    if subject_kind not in ("usernames", "cert_common_names"):
        raise ValueError(f"subject_kind must be 'usernames' or 'cert_common_names', got {subject_kind!r}")
    table = grants(keys) if table is None else table
    names = dict(subjects or {})
    rules: list[dict[str, Any]] = []
    zsubjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for subject, grant in table.items():
        validate_chunk(subject, "ACL subject")
        login = validate_chunk(names.get(subject, subject), f"name of ACL subject {subject!r}")
        rule_ids = []
        for kind, pairs in _MESSAGES.items():
            key_exprs = list(getattr(grant, kind))
            if not key_exprs:
                continue
            for i, (messages, flows) in enumerate(pairs):
                rule_id = f"{subject}-{kind}-{i}"
                rules.append({"id": rule_id, "messages": list(messages), "flows": list(flows),
                              "permission": "allow", "key_exprs": key_exprs})
                rule_ids.append(rule_id)
        zid = (zids or {}).get(subject)
        zsubjects.append({"id": subject, "zids": [zid]} if zid else {"id": subject, subject_kind: [login]})
        if rule_ids:
            policies.append({"id": f"{subject}-policy", "rules": rule_ids, "subjects": [subject]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": zsubjects,
            "policies": policies}


def acl_table(keys: Keys) -> str:
    """The grants as a Markdown table (docs/security.md holds this, kept in sync by a test)."""
    lines = ["| subject | puts | subscribes | queries | serves | liveliness |", "|---|---|---|---|---|---|"]
    base = f"{keys.base}/"

    def cell(values: Sequence[str]) -> str:
        return "<br>".join(f"`{v.removeprefix(base)}`" for v in values) or "-"

    for subject, grant in grants(keys).items():
        liveliness = [*(f"token {t.removeprefix(base)}" for t in grant.token),
                      *(f"watch {w.removeprefix(base)}" for w in grant.watch)]
        lines.append(f"| {subject} | {cell(grant.put)} | {cell(grant.subscribe)} | {cell(grant.query)} | "
                     f"{cell(grant.serve)} | {'<br>'.join(liveliness) or '-'} |")
    return "\n".join(lines)


def router_config(
    listen: Sequence[str], access_control: Mapping[str, Any] | None, dictionary_file: str | None = None,
    tls: Mapping[str, str | bool] | None = None, connect: Sequence[str] = (), zid: str | None = None,
    login: tuple[str, str] | None = None,
) -> dict[str, Any]:
    """A router's configuration: where it listens (and connects), who may log in, what each may do.

    Parameters
    ----------
    listen : sequence of str
        Endpoints, e.g. ``["tcp/127.0.0.1:7447"]`` or ``["tls/0.0.0.0:7447"]``. Any endpoint that is not on a
        loopback address must be ``tls/`` (or ``quic/``).
    access_control : mapping or None
        The :func:`acl_config` section; None leaves access open (only for tests of the open case).
    dictionary_file : str, optional
        File of ``user:password`` lines: when given, a session must log in with one of them.
    tls : mapping, optional
        ``transport/link/tls`` settings, e.g. ``{"listen_certificate": ..., "listen_private_key": ...,
        "root_ca_certificate": ..., "enable_mtls": True}``.
    connect : sequence of str, default=()
        Routers to connect to (the other site's); the same rule as ``listen`` applies.
    zid : str, optional
        The router's Zenoh id (hex), fixed so that a router it is connected by can name it in its ACL.
    login : (str, str), optional
        User and password this router logs in to the ``connect`` routers with.

    Returns
    -------
    config : dict
        The configuration as nested dictionaries (write it with ``json.dumps``: JSON is JSON5).

    Raises
    ------
    ValueError
        If a non-loopback endpoint is not encrypted, or a ``tls/`` endpoint is given without ``tls`` settings.
    """
    listen = list(listen)
    if not listen:
        raise ValueError("a router needs at least one listen endpoint, e.g. 'tcp/127.0.0.1:7447'")
    for endpoint in (*listen, *connect):
        protocol, _, address = endpoint.partition("/")
        if protocol in ("tls", "quic"):
            if not tls:
                raise ValueError(f"endpoint {endpoint!r} needs TLS settings (a certificate and its private key)")
        elif not _is_loopback(address):
            raise ValueError(
                f"endpoint {endpoint!r} is reachable from other hosts without encryption: use "
                f"'tls/{address}' with a certificate, or bind it to 127.0.0.1"
            )
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if connect:
        config["connect"] = {"endpoints": list(connect)}
    if zid is not None:
        config["id"] = zid
    transport: dict[str, Any] = {}
    usrpwd = {"dictionary_file": str(dictionary_file)} if dictionary_file is not None else {}
    if login is not None:
        usrpwd.update(user=login[0], password=login[1])
    if usrpwd:
        transport["auth"] = {"usrpwd": usrpwd}
    if tls:
        transport["link"] = {"tls": dict(tls)}
    if transport:
        config["transport"] = transport
    if access_control is not None:
        config["access_control"] = dict(access_control)
    return config


def _is_loopback(address: str) -> bool:
    """Whether ``host:port`` (with optional ``#options``) names the loopback interface."""
    host = address.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    return host in ("localhost", "::1") or host.startswith("127.")
