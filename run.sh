#!/bin/bash
source /work/main/.venv/bin/activate
export PYTHONPATH=/work/probe16
cd /work/probe16
python -m curriculum.cli run configs/$1.yaml --seed $2 --run-dir runs/$1_seed$2 --overwrite > runs/$1_seed$2.log 2>&1
