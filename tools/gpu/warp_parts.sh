# Local (dev machine): pack warp-lang (its wheel is 149 MB, over one device call's 64 MiB carry) into .warp/ as parts
# of 48 MiB and write tools/gpu/warp_parts.sha256 ("<sha256> <archive name> <number of parts>").
#   bash tools/gpu/warp_parts.sh
# The wheel's files less warp/examples and warp/tests (12 MB that MJX never imports) go into one tar.xz (xz -9:
# 94 MiB against the wheel's 142 MiB), so two parts are enough. Carry ONE part per warm device call, next to that
# call's own work, e.g. carry [".warp/w.partaa", ".cache"]; tools/gpu/setup.sh copies each part to
# /tmp/warp_parts and unpacks warp-lang into /tmp/site once all are there (checked against the sha256). The GL
# loaders and the other wheels must already be installed in /tmp/site by an earlier call on the same machine
# (carry [".whl", ".gl", ".cache"] first).
set -e
V=${WARP_VERSION:-1.19.0}
mkdir -p .warp/dl && rm -f .warp/*.part*
ls .warp/dl/warp_lang-$V-*manylinux*x86_64.whl >/dev/null 2>&1 || python3 -m pip download -q --no-deps -d .warp/dl "warp-lang==$V"
W=$(ls .warp/dl/warp_lang-$V-*manylinux*x86_64.whl | head -1)
T=$(mktemp -d); python3 -m zipfile -e "$W" "$T"
A=warp_lang-$V.tar.xz
tar cf - -C "$T" --exclude=warp/examples --exclude=warp/tests warp warp_lang-$V.dist-info | xz -T0 -9 > .warp/dl/$A
rm -rf "$T"
split -b 48m .warp/dl/$A .warp/w.part
echo "$(sha256sum .warp/dl/$A | cut -d' ' -f1) $A $(ls .warp/*.part* | wc -l)" > tools/gpu/warp_parts.sha256
ls -la .warp; cat tools/gpu/warp_parts.sha256
