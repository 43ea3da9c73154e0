# Sourced by the GPU scripts: installs md (no dependencies) into /tmp on a machine that has
# torch with CUDA and no network, trimesh from the wheels in .whl/ if it is missing, and
# defines md() to run the CLI from there.
export PYTHONUNBUFFERED=1
python3 -c "import trimesh" 2>/dev/null || python3 -m pip install -q --no-index --no-deps \
    --no-compile --target /tmp/site .whl/trimesh-*.whl
python3 -m pip install -q --no-index --no-deps --no-build-isolation --no-compile --upgrade \
    --target /tmp/mdsite . || exit 1
export PYTHONPATH=/tmp/mdsite:/tmp/site:${PYTHONPATH:-}
md() { python3 -m md_cli.main "$@"; }
