"""The served OpenAPI spec says what the service really answers (found with schemathesis)."""

from __future__ import annotations


def _spec(client) -> dict:
    r = client.get("/openapi.json")
    assert r.status_code == 200
    return r.json()


def test_the_request_example_in_the_spec_is_answered_with_200(student_client):
    # /docs "Try it out" and schema-driven clients start from the example: a placeholder
    # image there made every one of their requests a 400
    schema = _spec(student_client)["components"]["schemas"]["StrategyRequest"]
    (example,) = schema["examples"]
    r = student_client.post("/v1/strategy", json=example)
    assert r.status_code == 200, r.text


def test_metrics_are_documented_as_the_text_they_are(student_client):
    content = _spec(student_client)["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    r = student_client.get("/metrics")
    assert r.headers["content-type"].startswith("text/plain")
    assert list(content) == ["text/plain"]  # was application/json


def test_every_route_behind_the_token_documents_its_401(serve, student_ckpt):
    with serve(checkpoint_path=student_ckpt, api_token="s3cret-token") as c:
        guarded = [
            (path, method, op)
            for path, ops in _spec(c)["paths"].items()
            for method, op in ops.items()
            if op.get("security")
        ]
        assert {(p, m) for p, m, _ in guarded} == {
            ("/v1/strategy", "post"),
            ("/v1/strategies", "get"),
            ("/v1/backends", "get"),
            ("/metrics", "get"),
        }
        for path, method, op in guarded:
            r = c.request(method, path)
            assert r.status_code == 401 and r.json()["detail"], (path, r.text)
            doc = op["responses"].get("401")  # the GETs had none
            assert doc, path
            ref = doc["content"]["application/json"]["schema"]["$ref"]
            assert ref.endswith("/ErrorBody"), path


def test_readyz_documents_its_503(serve, tmp_path):
    with serve(checkpoint_path=tmp_path / "none.pt") as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["reason"]
        spec = _spec(c)
        doc = spec["paths"]["/readyz"]["get"]["responses"].get("503")  # was undocumented
        assert doc, spec["paths"]["/readyz"]
        ref = doc["content"]["application/json"]["schema"]["$ref"].rsplit("/", 1)[-1]
        schema = spec["components"]["schemas"][ref]
        assert set(schema["required"]) <= set(r.json()) and set(r.json()) <= set(
            schema["properties"]
        )


def test_a_422_body_is_documented_with_its_errors_list(student_client):
    r = student_client.post("/v1/strategy", json={"ego": {}})
    assert r.status_code == 422
    got = r.json()
    schemas = _spec(student_client)["components"]["schemas"]
    post = _spec(student_client)["paths"]["/v1/strategy"]["post"]
    ref = post["responses"]["422"]["content"]["application/json"]["schema"]["$ref"]
    schema = schemas[ref.rsplit("/", 1)[-1]]
    assert set(got) == set(schema["properties"]) == set(schema["required"])  # errors was not
    item = schemas[schema["properties"]["errors"]["items"]["$ref"].rsplit("/", 1)[-1]]
    assert all(set(e) == set(item["properties"]) for e in got["errors"])


def test_the_spec_asks_for_a_token_only_when_one_is_set(serve, student_ckpt, student_client):
    # an OpenAPI security requirement is mandatory: a service without a token answered the
    # requests its spec said needed one (schemathesis: "API accepts requests without auth")
    ops = [op for ops in _spec(student_client)["paths"].values() for op in ops.values()]
    assert not any(op.get("security") for op in ops)
    assert student_client.get("/v1/backends").status_code == 200
    with serve(checkpoint_path=student_ckpt, api_token="s3cret-token") as c:
        post = _spec(c)["paths"]["/v1/strategy"]["post"]
        assert post["security"] == [{"HTTPBearer": []}]
        assert c.get("/v1/backends").status_code == 401
