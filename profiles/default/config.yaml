# Workflow profile for a workstation; Snakemake picks up profiles/default/ next to the Snakefile.
cores: all
keep-going: true          # one bad video must not stop the others
printshellcmds: true
rerun-incomplete: true    # jobs killed mid-way (power cut, Ctrl-C) are redone, not trusted
