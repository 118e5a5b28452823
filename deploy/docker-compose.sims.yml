# Two more simulator servers (four in all): an override file for deploy/docker-compose.yml.
#
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.sims.yml up -d
#
# The learner takes a fixed list of sim URLs (GYRO_SIMS) and shards each run's instances across
# them; a run started after this change uses all four. For more, add sim-N like sim-3 below and
# append http://sim-N:50051 to GYRO_SIMS.
services:
  sim-3:
    extends:
      file: docker-compose.yml
      service: sim-1
  sim-4:
    extends:
      file: docker-compose.yml
      service: sim-1
  learner:
    environment:
      GYRO_SIMS: http://sim-1:50051,http://sim-2:50051,http://sim-3:50051,http://sim-4:50051
    depends_on:
      sim-3:
        condition: service_healthy
      sim-4:
        condition: service_healthy
