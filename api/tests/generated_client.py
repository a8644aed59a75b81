"""Calls a running `anyd serve` through a Python client generated from its own /openapi.json
(openapi-python-client), and each time sends the same request as plain HTTP (httpx): the
client's parsed answer must be the server's answer, field for field.

    python generated_client.py BASE_URL CLIENT_DIR IMAGE LAT LON

CLIENT_DIR holds the generated package `anyd_client`; IMAGE is a JPEG or PNG frame; (LAT, LON) a
point inside a city of the served map. Run by api/tests/generated_client.rs.
"""

import base64
import json
import sys

import httpx


def main(base, client_dir, image_path, lat, lon):
    sys.path.insert(0, client_dir)
    from anyd_client import Client
    from anyd_client.api.default import (
        lookup_batch,
        region,
        regions,
        waypoints,
        waypoints_batch,
        waypoints_upload,
    )
    from anyd_client.models import (
        City,
        Command,
        FrameAtPoint,
        FrameBatch,
        FrameInCity,
        FrameInRegion,
        FrameUpload,
        LookupResults,
        Point,
        PointFeature,
        PointFeatureCollection,
        PointGeometry,
        Prediction,
        RegionId,
        RegionMapSummary,
        RegionOfPoint,
        BatchPrediction,
    )
    from anyd_client.types import File

    client = Client(base_url=base, raise_on_unexpected_status=True, timeout=60)
    raw = httpx.Client(base_url=base, timeout=60)
    image = open(image_path, "rb").read()
    image_b64 = base64.b64encode(image).decode()
    calls = []

    def same(name, answer, kind, response):
        """`answer` (the client's) parsed as `kind`, equal to the raw `response`'s JSON."""
        assert response.status_code == 200, f"{name}: raw HTTP {response.status_code}: {response.text}"
        assert answer.status_code == 200, f"{name}: client {answer.status_code}: {answer.content!r}"
        assert isinstance(answer.parsed, kind), f"{name}: parsed as {type(answer.parsed)}"
        got, want = answer.parsed.to_dict(), response.json()
        assert got == want, f"{name}: the client read\n{json.dumps(got, sort_keys=True)}\nthe server sent\n{json.dumps(want, sort_keys=True)}"
        calls.append(name)
        return want

    # The map, to name a region and a city of it.
    summary = same("GET /v1/regions", regions.sync_detailed(client=client), RegionMapSummary, raw.get("/v1/regions"))
    city = summary["cities"][0]["code"]
    region_id = summary["cities"][0]["regions"][0]["id"]

    point = same(
        "GET /v1/region",
        region.sync_detailed(client=client, lat=lat, lon=lon),
        RegionOfPoint,
        raw.get("/v1/region", params={"lat": lat, "lon": lon}),
    )
    assert point["city"] == city or any(c["code"] == point["city"] for c in summary["cities"]), point

    points = [(lat, lon), (0.0, 0.0), (lat + 0.001, lon - 0.001)]
    answer = same(
        "POST /v1/regions/lookup (points)",
        lookup_batch.sync_detailed(client=client, body=[Point(lat=a, lon=o) for a, o in points]),
        LookupResults,
        raw.post("/v1/regions/lookup", json=[{"lat": a, "lon": o} for a, o in points]),
    )
    assert answer["count"] == 3 and answer["results"][1] is None, answer
    collection = PointFeatureCollection(
        type_="FeatureCollection",
        features=[PointFeature(geometry=PointGeometry(type_="Point", coordinates=[o, a])) for a, o in points],
    )
    same(
        "POST /v1/regions/lookup (GeoJSON)",
        lookup_batch.sync_detailed(client=client, body=collection),
        LookupResults,
        raw.post("/v1/regions/lookup", json=collection.to_dict()),
    )

    frame = {"image": image_b64, "speed": 4.5, "command": "left", "lat": lat, "lon": lon}
    answer = same(
        "POST /v1/waypoints (JSON)",
        waypoints.sync_detailed(
            client=client,
            body=FrameAtPoint(image=image_b64, speed=4.5, command=Command.LEFT, lat=lat, lon=lon),
        ),
        Prediction,
        raw.post("/v1/waypoints", json=frame),
    )
    assert answer["command"] == "left" and answer["region"]["source"] == "lookup", answer

    form = {"speed": "4.5", "command": "left", "lat": str(lat), "lon": str(lon)}
    upload = same(
        "POST /v1/waypoints/upload (multipart)",
        waypoints_upload.sync_detailed(
            client=client,
            body=FrameUpload(
                image=File(payload=open(image_path, "rb"), file_name="frame.jpg", mime_type="image/jpeg"),
                speed=4.5,
                command=Command.LEFT,
                lat=lat,
                lon=lon,
            ),
        ),
        Prediction,
        raw.post("/v1/waypoints/upload", data=form, files={"image": ("frame.jpg", image, "image/jpeg")}),
    )
    # The same frame, as JSON or as a form: the same answer.
    assert upload == answer, "the multipart upload and the JSON frame were answered differently"

    batch = FrameBatch(
        frames=[
            FrameAtPoint(image=image_b64, speed=4.5, command=Command.LEFT, lat=lat, lon=lon),
            FrameInRegion(image=image_b64, speed=0.0, region=RegionId(region_id)),
            FrameInCity(image=image_b64, speed=8.0, city=City(city)),
        ]
    )
    answers = same(
        "POST /v1/waypoints/batch",
        waypoints_batch.sync_detailed(client=client, body=batch),
        BatchPrediction,
        raw.post("/v1/waypoints/batch", json=batch.to_dict()),
    )
    sources = [r["region"]["source"] for r in answers["results"]]
    assert sources == ["lookup", "request", "city"], sources
    assert answers["results"][1]["region"]["id"] == region_id, answers["results"][1]
    print(f"{len(calls)} calls through the generated client, each answered as the server answers: {', '.join(calls)}")


if __name__ == "__main__":
    base, client_dir, image, lat, lon = sys.argv[1:]
    main(base, client_dir, image, float(lat), float(lon))
