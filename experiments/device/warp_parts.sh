# Local (dev machine): put the warp-lang wheel (149 MB, over one device call's 64 MiB carry) into .warp/ as parts
# of 55 MiB and write experiments/device/warp_parts.sha256 ("<sha256> <wheel name> <number of parts>").
#   bash experiments/device/warp_parts.sh
# Then carry ONE part per warm device call, next to that call's own work, e.g. carry [".warp/w.partaa", ".cache"];
# experiments/device/setup.sh copies each part to /tmp/warp_parts and installs warp-lang once all are there
# (checked against the sha256). The GL loaders and the other wheels must already be installed in /tmp/site by an
# earlier call of the same lease (carry [".whl", ".gl", ".cache"] first).
set -e
V=${WARP_VERSION:-1.19.0}
mkdir -p .warp/dl && rm -f .warp/*.part*
python3 -m pip download -q --no-deps -d .warp/dl "warp-lang==$V"
W=$(ls .warp/dl/warp_lang-$V-*manylinux*x86_64.whl | head -1)
split -b 55m "$W" .warp/w.part
echo "$(sha256sum "$W" | cut -d' ' -f1) $(basename "$W") $(ls .warp/*.part* | wc -l)" > experiments/device/warp_parts.sha256
ls -la .warp; cat experiments/device/warp_parts.sha256
