"""Key expressions: exact strings, namespace validation, wildcard matching (checked by Zenoh itself)."""

import dataclasses

import pytest
import zenoh

from teleassist.keys import SERVICES, Keys


def test_default_keys_exact_strings():
    keys = Keys()
    assert keys.operator_command == "teleassist/default/operator/command"
    assert keys.arm_state == "teleassist/default/arm/state"
    assert keys.task_frames == "teleassist/default/arm/frames"
    assert keys.frame_command == "teleassist/default/arm/frame_command"
    assert keys.arm_mode == "teleassist/default/arm/mode"
    assert keys.reference == "teleassist/default/fusion/reference"
    assert keys.fusion_status == "teleassist/default/fusion/status"
    assert keys.active_model == "teleassist/default/model/active"
    assert keys.health("model-training") == "teleassist/default/health/model-training"
    assert keys.alive("arm-simulation") == "teleassist/default/alive/arm-simulation"
    assert keys.alive_any == "teleassist/default/alive/*"
    assert keys.health_any == "teleassist/default/health/*"


def test_namespace_and_prefix():
    keys = Keys("left-arm", prefix="lab3/teleassist")
    assert keys.base == "lab3/teleassist/left-arm"
    assert keys.reference == "lab3/teleassist/left-arm/fusion/reference"
    assert keys.alive("operator-console") == "lab3/teleassist/left-arm/alive/operator-console"


def test_services():
    assert SERVICES == ("operator-console", "model-training", "assistance-fusion", "arm-simulation")


def test_keys_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError, match="namespace"):
        Keys().namespace = "other"


@pytest.mark.parametrize(
    ("namespace", "match"),
    [
        ("", r"namespace must be a non-empty string, got ''"),  # empty
        ("a/b", r"namespace 'a/b' contains '/'"),  # chunk separator
        ("*", r"namespace '\*' contains '\*'"),  # wildcard
        ("robot**", r"namespace 'robot\*\*' contains '\*'"),  # double wildcard
        ("$x", r"namespace '\$x' contains '\$'"),  # sub-chunk wildcard
        ("a?b", r"namespace 'a\?b' contains '\?'"),  # selector parameters
        ("a#b", r"namespace 'a#b' contains '#'"),  # fragment
        ("left arm", r"namespace 'left arm' contains ' '"),  # space
        ("left\tarm", r"namespace 'left\\tarm' contains '\\t'"),  # tab
        (3, r"namespace must be a string, got int 3"),  # not a string
    ],
)
def test_namespace_validation(namespace, match):
    with pytest.raises(ValueError, match=match):
        Keys(namespace)


@pytest.mark.parametrize(
    ("prefix", "match"),
    [
        ("", r"prefix must be a non-empty string"),  # empty
        ("a//b", r"prefix chunk of 'a//b' must be a non-empty string"),  # empty chunk
        ("/teleassist", r"prefix chunk of '/teleassist' must be a non-empty string"),  # leading slash
        ("tele*", r"prefix chunk of 'tele\*' 'tele\*' contains '\*'"),  # wildcard
    ],
)
def test_prefix_validation(prefix, match):
    with pytest.raises(ValueError, match=match):
        Keys(prefix=prefix)


def test_service_validation():
    with pytest.raises(ValueError, match=r"service 'a/b' contains '/'"):
        Keys().alive("a/b")
    with pytest.raises(ValueError, match=r"service '\*' contains '\*'"):
        Keys().health("*")


def test_every_key_is_a_valid_canonical_zenoh_key_expression():
    keys = Keys("robot_1.a-b")
    concrete = [
        keys.operator_command,
        keys.arm_state,
        keys.task_frames,
        keys.frame_command,
        keys.arm_mode,
        keys.reference,
        keys.fusion_status,
        keys.active_model,
        *(keys.health(s) for s in SERVICES),
        *(keys.alive(s) for s in SERVICES),
    ]
    assert len(set(concrete)) == len(concrete)
    for key in [*concrete, keys.alive_any, keys.health_any]:
        assert str(zenoh.KeyExpr(key)) == key  # Zenoh accepts it and it is already canonical
    # No concrete key overlaps another: each stream has its own key.
    for a in concrete:
        for b in concrete:
            assert zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)) == (a == b)


def test_wildcards_match_exactly_their_services():
    keys = Keys()
    alive_any = zenoh.KeyExpr(keys.alive_any)
    health_any = zenoh.KeyExpr(keys.health_any)
    for service in SERVICES:
        assert alive_any.includes(zenoh.KeyExpr(keys.alive(service)))
        assert not alive_any.intersects(zenoh.KeyExpr(keys.health(service)))
        assert health_any.includes(zenoh.KeyExpr(keys.health(service)))
        assert not health_any.intersects(zenoh.KeyExpr(keys.alive(service)))
    # Other namespaces and other streams are not matched.
    assert not alive_any.intersects(zenoh.KeyExpr(Keys("other").alive("arm-simulation")))
    assert not alive_any.intersects(zenoh.KeyExpr(keys.arm_state))
    # A namespace wildcard built from the same prefix sees every robot's tokens.
    every_robot = zenoh.KeyExpr("teleassist/*/alive/*")
    assert every_robot.includes(zenoh.KeyExpr(Keys("other").alive("arm-simulation")))
    assert every_robot.includes(alive_any)


@pytest.mark.parametrize(
    ("key", "service"),
    [
        ("teleassist/default/alive/arm-simulation", "arm-simulation"),  # liveliness token
        ("teleassist/default/health/model-training", "model-training"),  # health queryable
        ("teleassist/other/alive/arm-simulation", None),  # other namespace
        ("teleassist/default/alive/", None),  # no service
        ("teleassist/default/alive/a/b", None),  # deeper key
        ("teleassist/default/arm/state", None),  # not a service key
    ],
)
def test_service_from_key(key, service):
    assert Keys().service_from_key(key) == service


def test_active_model_of_any_namespace() -> None:
    from teleassist.keys import active_model_any, namespace_from_active_model_key

    wildcard = active_model_any()
    assert wildcard == "teleassist/*/model/active"
    assert zenoh.KeyExpr(wildcard).intersects(zenoh.KeyExpr(Keys("left-arm").active_model))
    assert active_model_any("lab3/teleassist") == "lab3/teleassist/*/model/active"
    assert namespace_from_active_model_key(Keys("left-arm").active_model) == "left-arm"
    assert namespace_from_active_model_key(wildcard) is None  # a wildcard names no namespace
    assert namespace_from_active_model_key(Keys("left-arm").arm_state) is None
    assert namespace_from_active_model_key("teleassist/a/b/model/active") is None  # two chunks
