"""Every environment variable flexform reads, named once.

The supervisor sets the first six for each process it starts; the rest are for people.
"""

ENV_CONNECT = "FLEXFORM_ZENOH_CONNECT"  # Zenoh endpoints to connect to (comma-separated)
ENV_LISTEN = "FLEXFORM_ZENOH_LISTEN"  # Zenoh endpoints to listen on
ENV_ZENOH_PROFILE = "FLEXFORM_ZENOH_PROFILE"  # a deploy/zenoh/<name>.json5 profile, or a path
ENV_RUN_DIR = "FLEXFORM_RUN_DIR"  # the run folder: stats/, published/, faults/
ENV_SEED = "FLEXFORM_SEED"  # the run's seed (the fault layer's decisions)
ENV_MODE = "FLEXFORM_MODE"  # lockstep | realtime
ENV_FAULTS = "FLEXFORM_FAULTS"  # a faults TOML every node's fault layer starts from
ENV_STACK_FILE = "FLEXFORM_STACK_FILE"  # the stack file of the run (the recorder's metadata)
ENV_RT_PRIORITY = "FLEXFORM_RT_PRIORITY"  # 1..99: the node runs under SCHED_RR (the stack's rt_priority)
ENV_CREDENTIALS = "FLEXFORM_CREDENTIALS"  # a secure run's credentials file (common.credentials)
ENV_KEYS = "FLEXFORM_KEYS"  # an mTLS run's key folder (common.keys)
ENV_CPROFILE = "FLEXFORM_PROFILE"  # a folder: each node writes <service>-<pid>.prof there (cProfile)
