# Slurm launcher for sweeps (needs `pip install -e ".[cluster]"`; docs/sweeps.md):
#   python -m phase_rl.train -m hydra/launcher=slurm +experiment=estimator seed=0,1,2
# Edit the values below for your cluster, or override one on the command line
# (hydra.launcher.partition=gpu). This file extends the plugin's own config
# (hydra_plugins/hydra_submitit_launcher/config.py: SlurmQueueConf): every key there can be
# set here. It cannot be named submitit_slurm.yaml: it would shadow the config it extends.
defaults:
  - submitit_slurm

partition: null            # your partition (`sinfo -s` lists them); null: the cluster's default one
account: null              # --account, where the cluster bills a project
qos: null                  # --qos
timeout_min: 240           # --time of each job, in minutes; a job past it is killed (no failed.json)
cpus_per_task: ${threads}  # one CPU per torch thread: set `threads=N`, not this key
gpus_per_node: null        # 1 for a GPU per job, together with device=cuda
mem_gb: 8                  # --mem of each job, in GB
array_parallelism: 64      # jobs of the sweep's job array running at once
name: phase_rl_${name}     # job name in squeue
setup: []                  # shell lines run before the job, e.g. ["source ~/venvs/phase_rl/bin/activate"]
additional_parameters: {}  # any other sbatch option, e.g. {mail-type: END, mail-user: you@example.org}
