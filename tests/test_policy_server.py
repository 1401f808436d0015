"""The policy server and its client over zenoh on 127.0.0.1 (peer mode, no scouting)."""

from __future__ import annotations

import socket

import numpy as np
import pytest
import zenoh

from policies.server import PolicyServer, RemotePolicy, RemotePolicyError
from policies.transport import ProtocolError, pack, peer_config, unpack


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def sessions():
    endpoint = f"tcp/127.0.0.1:{_port()}"
    server = zenoh.open(peer_config(listen=[endpoint]))
    client = zenoh.open(peer_config(connect=[endpoint]))
    yield server, client
    client.close()
    server.close()


def _chunk(inputs: dict[str, np.ndarray]) -> np.ndarray:
    state = inputs["state"]
    if state.shape != (14,):
        raise ValueError(f"state must have shape (14,), got {state.shape}")
    return np.tile(state, (50, 1)) + np.arange(50)[:, None]


def test_arrays_round_trip_through_msgpack():
    msg = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "m": np.array([True, False]), "n": 3, "s": "x"}
    out = unpack(pack(msg))
    np.testing.assert_array_equal(out["a"], msg["a"])
    assert out["a"].dtype == np.float32 and out["a"].flags.writeable
    assert out["m"].dtype == np.bool_ and out["n"] == 3 and out["s"] == "x"
    with pytest.raises(ProtocolError):
        unpack(b"\xc1 not msgpack")
    with pytest.raises(ProtocolError, match="bad array"):
        unpack(pack({"a": {"__nd__": True, "dtype": "<f8", "shape": [3], "data": b"\x00" * 5}}))


def test_inference_and_metadata_round_trip(sessions):
    server_s, client_s = sessions
    server = PolicyServer(server_s, "test", _chunk, {"horizon": 50, "action_dim": 14})
    policy = RemotePolicy(client_s, "test", timeout_s=5.0)
    # as a client does: the server's queryables reach a just-connected session after a moment
    # (a loaded host once took longer than the first request)
    assert policy.wait_for_server() == {"horizon": 50, "action_dim": 14}
    state = np.linspace(0.0, 1.3, 14)
    actions = policy({"state": state})
    np.testing.assert_allclose(actions, _chunk({"state": state}))
    assert policy.metadata() == {"horizon": 50, "action_dim": 14}
    assert {"decode_ms", "infer_ms", "round_trip_ms"} <= set(policy.last_timings)
    print(f"\npolicy server round trip: {policy.last_timings['round_trip_ms']:.2f} ms")
    server.close()


def test_a_bad_request_gets_an_error_reply_and_the_server_goes_on(sessions):
    server_s, client_s = sessions
    server = PolicyServer(server_s, "test", _chunk, {})
    policy = RemotePolicy(client_s, "test", timeout_s=5.0)
    policy.wait_for_server()
    with pytest.raises(RemotePolicyError, match=r"state must have shape \(14,\)"):
        policy({"state": np.zeros(3)})
    with pytest.raises(RemotePolicyError, match="KeyError"):
        policy({"other": np.zeros(3)})
    assert policy({"state": np.zeros(14)}).shape == (50, 14)
    assert server.errors == 2 and server.requests == 3
    server.close()


def test_no_server_is_a_clear_error(sessions):
    _, client_s = sessions
    with pytest.raises(RemotePolicyError, match="no policy server reachable"):
        RemotePolicy(client_s, "nobody", timeout_s=0.3)({"state": np.zeros(14)})
    with pytest.raises(RemotePolicyError, match="no policy server reachable"):
        RemotePolicy(client_s, "nobody", timeout_s=0.3).wait_for_server(timeout_s=0.3)
