# Sourced by the device scripts (gpu_learner.sh, gpu_profile.sh, gpu_ncu.sh, gpu_pass.sh) after .devwarp/b/unpack.sh:
# the environment every GPU measurement runs in, the card's name in $OUT/gpu.txt, and lim.
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=cuda
export DMFD_COMMIT=${COMMIT:-unknown}  # the machine's tree has no .git or a stale one (provenance.commit)
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
# lim SECONDS CMD...: the command under a time limit, then its exit status and its first words
lim() { local t=$1; shift; timeout "$t" "$@"; echo "[rc=$? ${*:1:12}]" | cut -c1-200; }
