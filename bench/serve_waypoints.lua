-- wrk script: POST /v1/waypoints with a JSON body read from $ANYD_BENCH_BODY (one frame, base64 JPEG).
local f = assert(io.open(os.getenv("ANYD_BENCH_BODY"), "rb"))
wrk.method = "POST"
wrk.body = f:read("*a")
f:close()
wrk.headers["Content-Type"] = "application/json"
