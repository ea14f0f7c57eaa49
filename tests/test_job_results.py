"""Every job kind's result matches the model openapi.json documents for it (a distance
job's is POST /distances's answer, a registration's its own): once documented as a matrix's
for all of them."""

from service.api.models import AtlasResult, DistanceResponse, MatrixResult, RegistrationResult

from factories import deform, ellipse
from helpers import upload_arrays, wait


def test_each_job_kind_answers_its_documented_result(client):
    x, e = ellipse(30)
    a, b = upload_arrays(client, x, e, "a")["id"], upload_arrays(client, deform(x, 0.2), e, "b")["id"]
    metric = {"lengthscale": 0.3}
    jobs = {
        "matrix": client.post("/matrices", json={"shapes": [a, b], "metric": metric}).json()["job_id"],
        "distance": client.post(
            "/distances", params={"async": "true"}, json={"source": a, "target": b, "metric": metric}
        ).json()["job_id"],
        "registration": client.post(
            "/registrations",
            json={
                "source": a,
                "target": b,
                "metric": metric,
                "deformation": {"lengthscale": 0.5},
                "max_iterations": 3,
                "store_result": True,
            },
        ).json()["job_id"],
        "atlas": client.post(
            "/atlases",
            json={
                "subjects": [a, b],
                "metric": metric,
                "deformation": {"lengthscale": 0.5},
                "max_iterations": 3,
                "store_result": True,
            },
        ).json()["job_id"],
    }
    models = {
        "matrix": MatrixResult,
        "distance": DistanceResponse,
        "registration": RegistrationResult,
        "atlas": AtlasResult,
    }
    for kind, job in jobs.items():
        assert wait(client, job)["status"] == "succeeded"
        body = client.get(f"/jobs/{job}/result").json()
        models[kind].model_validate(body)
        assert set(body) == set(models[kind].model_fields), kind
    doc = client.get("/openapi.json").json()
    schema = doc["paths"]["/jobs/{job_id}/result"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert {r["$ref"].rsplit("/", 1)[1] for r in schema["anyOf"]} == {
        "MatrixResult",
        "DistanceResponse",
        "RegistrationResult",
        "AtlasResult",
    }
