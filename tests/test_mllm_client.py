"""The MLLM client against a FAKE endpoint: a local HTTP server this test starts on 127.0.0.1 that
speaks the OpenAI chat-completions wire format with scripted replies (no LLM is reachable here)."""

import numpy as np
import pytest
from fake_openai import FakeEndpoint

from mart_dist.agents.mllm import (
    BudgetExhausted,
    MllmUnavailable,
    action_from_answer,
    user_message,
)
from mart_dist.agents.mllm.openai_api import OpenAIChatClient
from mart_dist.config import MllmConfig


@pytest.fixture
def endpoint(request):
    ep = FakeEndpoint(getattr(request, "param", []))
    yield ep
    ep.close()


def _client(ep, monkeypatch, **kw):
    monkeypatch.setenv("MART_TEST_KEY", "sk-test-secret")
    cfg = MllmConfig(base_url=ep.url, model="fake-vlm", api_key_env="MART_TEST_KEY", backoff_base_s=0.0, **kw)
    sleeps = []
    return OpenAIChatClient(cfg, sleep=sleeps.append), sleeps


@pytest.mark.parametrize("endpoint", [[(200, "Reasoning: go.\nAction: Take red ball 1")]], indirect=True)
def test_request_shape_images_roles_and_usage(endpoint, monkeypatch):
    client, _ = _client(endpoint, monkeypatch)
    img = np.zeros((4, 4, 3), np.uint8)
    text = client.chat([{"role": "system", "content": "You are an agent."}, user_message("task: go", [img, img])])
    assert text.endswith("Take red ball 1")
    req = endpoint.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sk-test-secret"
    body = req["body"]
    assert body["model"] == "fake-vlm" and [m["role"] for m in body["messages"]] == ["system", "user"]
    parts = body["messages"][1]["content"]
    assert parts[0] == {"type": "text", "text": "task: go"}
    assert [p["image_url"]["url"][:22] for p in parts[1:]] == ["data:image/png;base64,"] * 2
    assert client.usage.requests == 1 and client.usage.prompt_tokens == 11 and client.usage.completion_tokens == 3
    assert "detail" not in parts[1]["image_url"]


def test_image_detail_is_sent_when_configured(endpoint, monkeypatch):
    client, _ = _client(endpoint, monkeypatch, image_detail="low")
    client.chat([{"role": "system", "content": "x"}, user_message("go", [np.zeros((4, 4, 3), np.uint8)])])
    parts = endpoint.requests[0]["body"]["messages"][1]["content"]
    assert parts[0] == {"type": "text", "text": "go"} and parts[1]["image_url"]["detail"] == "low"


@pytest.mark.parametrize("endpoint", [[(429, "slow down"), (500, "oops"), (200, "Action: MoveAhead")]], indirect=True)
def test_429_and_500_are_retried_with_backoff(endpoint, monkeypatch):
    client, sleeps = _client(endpoint, monkeypatch, max_retries=3)
    assert client.chat([user_message("hi")]) == "Action: MoveAhead"
    assert len(endpoint.requests) == 3 and client.usage.retries == 2 and len(sleeps) == 2


@pytest.mark.parametrize("endpoint", [[(500, "down")] * 3], indirect=True)
def test_persistent_failure_is_an_infra_error(endpoint, monkeypatch):
    client, _ = _client(endpoint, monkeypatch, max_retries=2)
    with pytest.raises(MllmUnavailable, match="after 3 attempts"):
        client.chat([user_message("hi")])


@pytest.mark.parametrize("endpoint", [[(401, "bad key")]], indirect=True)
def test_auth_error_is_not_retried_and_key_never_leaks(endpoint, monkeypatch):
    client, _ = _client(endpoint, monkeypatch)
    with pytest.raises(MllmUnavailable) as err:
        client.chat([user_message("hi")])
    assert len(endpoint.requests) == 1 and "sk-test-secret" not in str(err.value)


@pytest.mark.parametrize("endpoint", [[("sleep", 2.0), ("sleep", 2.0)]], indirect=True)
def test_timeout_is_retried_then_an_infra_error(endpoint, monkeypatch):
    client, _ = _client(endpoint, monkeypatch, timeout_s=0.3, max_retries=1)
    with pytest.raises(MllmUnavailable, match="APITimeoutError"):
        client.chat([user_message("hi")])


def test_budget_is_enforced(endpoint, monkeypatch):
    client, _ = _client(endpoint, monkeypatch, max_requests=2)
    client.chat([user_message("a")])
    client.chat([user_message("b")])
    with pytest.raises(BudgetExhausted):
        client.chat([user_message("c")])
    assert len(endpoint.requests) == 2


def test_missing_key_variable_is_named(monkeypatch):
    monkeypatch.delenv("MART_NO_SUCH_KEY", raising=False)
    with pytest.raises(MllmUnavailable, match="MART_NO_SUCH_KEY"):
        OpenAIChatClient(MllmConfig(api_key_env="MART_NO_SUCH_KEY"))


@pytest.mark.parametrize(
    "answer,action",
    [
        ("Reasoning: the ball is ahead.\nAction: MoveAhead", "MoveAhead"),
        ("**Action:** Take red ball 1.", "Take red ball 1"),
        ("action:   put red ball 1 next to blue box 2 ", "put red ball 1 next to blue box 2"),
        ("Action: RotateLeft_90\nAction: `MoveAhead`", "MoveAhead"),
        ("I think I should move ahead.", None),
        ("Action:", None),
        ("", None),
    ],
)
def test_action_line_parsing(answer, action):
    assert action_from_answer(answer) == action
