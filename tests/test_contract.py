"""The contract in one place each: the predict request's and response's fields (client.protocol.REQUEST_FIELDS,
RESPONSE_FIELDS), which the clients' signatures, the server's checks and the OpenAPI document follow; and one table
of error codes and their HTTP statuses (client.errors.ERROR_STATUS): every code the server answers with is in it,
the server's errors take their status from it, and the clients type an error by it."""

from __future__ import annotations

import inspect
import re

import pytest
from conftest import REPO

from client import PolicyRejected, PolicyServerError, PolicyTimeout, PolicyUnavailable
from client.base import BasePolicyClient
from client.errors import ERROR_STATUS, error_from_body
from client.protocol import REQUEST_FIELDS, RESPONSE_FIELDS, build_request
from server import openapi, service
from server.errors import ApiError, bad_request, invalid


def test_the_request_fields_are_the_clients_signatures_the_servers_checks_and_the_openapi_document():
    names = [f.name for f in REQUEST_FIELDS]
    assert sorted(inspect.signature(build_request).parameters) == sorted(names)
    assert list(inspect.signature(BasePolicyClient.predict).parameters) == ["self", "obs", "fields"]  # forwarded
    assert service.REQUEST_FIELDS == tuple(names)
    doc = openapi.PREDICT_OPENAPI
    request = doc["requestBody"]["content"]["application/json"]["schema"]
    assert list(request["properties"]) == names and request["required"] == ["obs"]
    assert request["additionalProperties"] is False and request["properties"]["request_id"]["maxLength"] == 128
    response = doc["responses"]["200"]["content"]["application/msgpack"]["schema"]
    assert list(response["properties"]) == [f.name for f in RESPONSE_FIELDS]
    assert {"actions", "request_id", "timing"} <= set(response["required"])
    error = doc["responses"]["503"]["content"]["application/json"]["schema"]["properties"]["error"]
    assert error["properties"]["code"]["enum"] == sorted(ERROR_STATUS)
    assert "shutting_down" in doc["responses"]["503"]["description"]


def test_every_code_the_server_answers_with_is_in_the_table():
    sent = set()
    for path in (REPO / "server").glob("*.py"):
        sent |= set(re.findall(r'ApiError\(\s*"([a-z_]+)"', path.read_text()))
    sent |= {bad_request("x").code, invalid("x").code}
    assert sent and sent <= set(ERROR_STATUS), sorted(sent - set(ERROR_STATUS))
    assert set(ERROR_STATUS) - sent <= {"not_found", "method_not_allowed", "http_error"}  # the framework's (app.py)


def test_the_server_takes_each_status_from_the_table_and_refuses_an_unknown_code():
    for code, status in ERROR_STATUS.items():
        if status is not None:
            assert ApiError(code, "m").status == status == ApiError(code, "m").body()["error"]["detail"]["status"]
    assert ApiError("http_error", "m", status=418).status == 418
    with pytest.raises(ValueError, match="overloaded"):
        ApiError("overloaded", "m")
    with pytest.raises(ValueError, match="http_error"):
        ApiError("http_error", "m")  # the framework's refusals carry their own status


@pytest.mark.parametrize("code", sorted(c for c, s in ERROR_STATUS.items() if s is not None))
def test_clients_type_every_code_by_its_status_even_without_one(code):
    want = {504: PolicyTimeout, 503: PolicyUnavailable}.get(ERROR_STATUS[code])
    want = want or (PolicyRejected if ERROR_STATUS[code] < 500 else PolicyServerError)
    body = {"error": {"code": code, "message": "m", "detail": {}}}  # no status anywhere: typed by the code
    err = error_from_body(None, body)
    assert type(err) is want and err.status == ERROR_STATUS[code] and err.code == code
