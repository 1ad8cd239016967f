# Cluster profile: every job of the workflow becomes one SLURM job, submitted by
# snakemake-executor-plugin-slurm 2.8 (pip install snakemake-executor-plugin-slurm==2.8.0).
#   snakemake --profile profiles/slurm --workflow-profile none --configfile DIR/config.yaml
# `--workflow-profile none` keeps the workstation profile (profiles/default, `cores: all`) out:
# merged in, it would cap every job's threads, hence --cpus-per-task, at the login node's CPUs.
# Run from a login node (not inside an salloc/sbatch job), with the working directory, the
# data and this virtualenv on a file system the compute nodes share. Edit the two placeholders
# below first; partition and account live here, never in the rules.
executor: slurm
jobs: 100                 # at most this many SLURM jobs queued or running at once
keep-going: true          # one bad video must not stop the others
rerun-incomplete: true    # jobs killed mid-way (time limit, node failure) are redone, not trusted
printshellcmds: true
latency-wait: 60          # shared file systems can show a job's outputs late on the login node

# Fallbacks for a rule that declares no resources of its own (every rule of this workflow
# declares threads, mem_mb and runtime). Values are read as Python expressions, and a name that
# is not one stays a string: write a partition or account that is also a Python name (all, id,
# input, max ...) in inner quotes, e.g. slurm_account: "'all'".
default-resources:
  slurm_partition: "<your-partition>"   # PLACEHOLDER: `sinfo -s` lists the partitions
  slurm_account: "<your-account>"       # PLACEHOLDER: `sacctmgr show assoc user=$USER` lists yours
  mem_mb: 2000            # sbatch --mem (MB)
  runtime: 60             # sbatch -t (minutes)

# Per-rule overrides (they replace what the rule declares; threads -> --cpus-per-task):
# set-resources:
#   reconstruct:
#     mem_mb: 16000
#     runtime: 240
#     slurm_partition: "<your-long-partition>"
#   localize:
#     runtime: 120
# set-threads:
#   reconstruct: 8

# Options of the SLURM plugin (snakemake --help, "slurm executor plugin settings"):
slurm-jobname-prefix: calyxcheck       # SLURM job names are calyxcheck_<run id> in squeue
# slurm-logdir: logs/slurm             # default .snakemake/slurm_logs/ in the working directory
# slurm-keep-successful-logs: true     # default: a SLURM log is kept only when its job fails
# slurm-delete-logfiles-older-than: 10 # days; <= 0 keeps them all
# slurm-efficiency-report: true        # CSV of CPU/memory use per job at the end (needs sacct)
# slurm-qos: "<your-qos>"
# slurm-requeue: true                  # let SLURM requeue jobs of preempted/failed nodes
# slurm-array-jobs: frames             # submit the many `frames` jobs as one job array
# retries: 1                           # resubmit a failed job once (e.g. after a node failure)
