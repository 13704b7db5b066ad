# Work-pool deployments (docs/operations.md, "Scheduled refresh"). From the repository root, with PREFECT_API_URL
# set and SPOTTER_CATALOG naming the catalog folder:
#   prefect work-pool create spotter --type process     (once)
#   prefect deploy --all
#   prefect worker start --pool spotter
# No machine's paths live here: the build step below reads them from the environment of `prefect deploy`
# (SPOTTER_CATALOG; optional SPOTTER_BUNDLE_OUT, SPOTTER_DASK_ADDRESS), and the worker runs
# the flows from the folder `prefect deploy` ran in (Prefect's default pull step when this file declares none).
# `python -m spotter.flows.serve` serves deployments of other names (serve-refresh, serve-bundle): no collision.
name: spotter
prefect-version: 3.9.8

build:
  - spotter.flows.serve.deploy_environment:
      id: env

deployments:
  - name: nightly-refresh
    entrypoint: flows/refresh.py:refresh_stale
    description: Rebuild the stale tiles of the catalog (age, config, codebook, OSM, newer imagery).
    schedules:
      - cron: "0 3 * * *"
        timezone: UTC
    # one refresh at a time; a run that comes due while the previous one still runs is cancelled
    concurrency_limit:
      limit: 1
      collision_strategy: CANCEL_NEW
    parameters:
      catalog_dir: "{{ env.catalog }}"
      max_age_days: 30
      workers: 2
      dask_address: "{{ env.dask_address }}"
    tags: [spotter, refresh]
    work_pool:
      name: spotter
      job_variables: {}

  - name: weekly-bundle
    entrypoint: flows/bundle.py:ship_bundle
    description: Export the whole catalog area into a bundle for devices (signed by the catalog's TUF repository).
    schedules:
      - cron: "0 4 * * 1"
        timezone: UTC
    concurrency_limit:
      limit: 1
      collision_strategy: CANCEL_NEW
    parameters:
      catalog_dir: "{{ env.catalog }}"
      out: "{{ env.bundle_out }}"
      bbox: "-180,-80,180,84"
    tags: [spotter, bundle]
    work_pool:
      name: spotter
      job_variables: {}

  - name: build-region
    entrypoint: flows/run.py:build_on_dask
    description: >-
      Build (or resume) one region on Dask; run it with its spec, e.g.
      --params '{"spec": {"region": "helsinki", "imagery": "gsv"}}'.
    parameters:
      spec: {region: eixample, imagery: sim}
      catalog_dir: "{{ env.catalog }}"
      config: {}
      workers: 2
      dask_address: "{{ env.dask_address }}"
    tags: [spotter, build]
    work_pool:
      name: spotter
      job_variables: {}
