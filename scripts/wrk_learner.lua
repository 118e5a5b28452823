-- wrk script: cycles through the learner's read endpoints, as `gyro-server bench http` does.
-- Usage: RUN=run-1 wrk -t1 -c8 -d10s --latency -s scripts/wrk_learner.lua http://127.0.0.1:PORT
local run = os.getenv("RUN") or "run-1"
local paths = { "/api/runs", "/api/runs/" .. run, "/metrics", "/healthz" }
local i = 0
request = function()
  i = i % #paths + 1
  return wrk.format("GET", paths[i])
end
