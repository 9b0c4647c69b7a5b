#!/usr/bin/env bash
# Builds libgphoto2 with its virtual USB camera (vusb) for the `gphoto2` backend's tests.
#
# Debian's libgphoto2 has no vusb port driver, so this script builds Debian's own source
# package of the installed version with `--enable-vusb`, only the camlibs the tests need
# (`ptp2` for the virtual Nikon, `directory` for the "Directory Browse" driver) and only the
# `disk` and `vusb` port drivers, into a cache folder. It is idempotent: a finished build
# (stamp file naming the version and the options) is reused.
#
# Run as root on Debian 12 (CI runs it before the feature-gated tests). Afterwards:
#   . "$HOME/.cache/kreisel/libgphoto2-vusb/env.sh"
#   KREISEL_GPHOTO2_VUSB=1 cargo test -p kreisel-hal --features gphoto2 --test gphoto2
#
# Traps this script takes care of (see firmware-notes/cameras.md):
# - `libgphoto2_port/vusb/vcamera.h` says `#undef FUZZ_PTP`; without FUZZ_PTP the virtual
#   camera only answers when a trace file named like the port (`001,001`) sits in the working
#   directory. The script turns the `#undef` into a `#define`.
# - the virtual camera serves the files under its picture folder, fixed at build time
#   (`$(datadir)/libgphoto2_port/<version>/vcamera`), and a capture duplicates a JPEG found
#   there: without `DCIM/` holding at least one JPEG, capture fails. The script copies
#   `hal/tests/data/vusb/DSC_0001.JPG` (which carries EXIF DateTimeOriginal) into
#   `DCIM/100NIKON/`.
set -euo pipefail

export DEBIAN_FRONTEND=noninteractive

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${KREISEL_GPHOTO2_VUSB_CACHE:-$HOME/.cache/kreisel/libgphoto2-vusb}"
prefix="$cache/prefix"
stamp="$cache/build.stamp"
sample_jpeg="$repo_root/hal/tests/data/vusb/DSC_0001.JPG"
# Bump when the build options change, so a stale cache is rebuilt.
options_version="vusb-1 camlibs=ptp2,directory iolibs=disk,vusb"

log() { printf '[gphoto2-vusb] %s\n' "$*" >&2; }

# Installs the given packages when any of them is missing (apt-get update first).
apt_updated=0
ensure_packages() {
    local missing=()
    local p
    for p in "$@"; do
        if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed'; then
            missing+=("$p")
        fi
    done
    if [ "${#missing[@]}" -gt 0 ]; then
        if [ "$apt_updated" = 0 ]; then
            log "apt-get update"
            apt-get update -q
            apt_updated=1
        fi
        log "installing ${missing[*]}"
        apt-get install -y -q --no-install-recommends "${missing[@]}"
    fi
}

# What the gphoto2 crate's build (bindgen) and link need, with or without the vusb build.
ensure_packages pkg-config libgphoto2-dev libclang-dev

# The version of the installed libgphoto2, whose source package is built.
version="$(dpkg-query -W -f='${Version}' libgphoto2-dev)"
upstream="${version%%-*}"
upstream="${upstream#*:}"
want_stamp="libgphoto2 $version; $options_version"

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want_stamp" ] && [ -f "$prefix/lib/pkgconfig/libgphoto2.pc" ]; then
    log "cached build of libgphoto2 $version with vusb in $prefix"
else
    log "building libgphoto2 $version with vusb into $prefix"
    # Build tools and the libraries the chosen camlibs and port drivers use.
    ensure_packages build-essential dpkg-dev libltdl-dev libexif-dev

    # `apt-get source` needs a deb-src entry; add one mirroring the configured deb entries.
    if [ -z "$(apt-cache showsrc libgphoto2 2>/dev/null | head -n 1)" ]; then
        if [ -f /etc/apt/sources.list.d/debian.sources ]; then
            # deb822 format (Debian 12's default): the same stanzas with `Types: deb-src`.
            log "adding deb-src stanzas (from debian.sources) to /etc/apt/sources.list.d/kreisel-deb-src.sources"
            sed 's/^Types:.*/Types: deb-src/' /etc/apt/sources.list.d/debian.sources \
                >/etc/apt/sources.list.d/kreisel-deb-src.sources
        elif grep -Eqs '^[[:space:]]*deb[[:space:]]' /etc/apt/sources.list; then
            log "adding deb-src lines (from sources.list) to /etc/apt/sources.list.d/kreisel-deb-src.list"
            grep -E '^[[:space:]]*deb[[:space:]]' /etc/apt/sources.list |
                sed -E 's/^[[:space:]]*deb[[:space:]]/deb-src /' \
                    >/etc/apt/sources.list.d/kreisel-deb-src.list
        else
            log "no Debian entry in /etc/apt/sources.list or /etc/apt/sources.list.d/debian.sources to mirror as deb-src"
            exit 1
        fi
        apt-get update -q
        apt_updated=1
        if [ -z "$(apt-cache showsrc libgphoto2 2>/dev/null | head -n 1)" ]; then
            log "apt-cache showsrc libgphoto2 finds nothing even after adding deb-src"
            exit 1
        fi
    fi

    work="$cache/src"
    rm -rf "$work" "$prefix" "$stamp"
    mkdir -p "$work"
    (
        cd "$work"
        # The exact version of the installed -dev package, so headers and library agree.
        apt-get source -q "libgphoto2=$version"
    )
    srcdir="$(find "$work" -mindepth 1 -maxdepth 1 -type d -name 'libgphoto2-*' | head -n 1)"
    if [ -z "$srcdir" ]; then
        log "apt-get source left no libgphoto2-* folder in $work"
        exit 1
    fi
    vcamera_h="$srcdir/libgphoto2_port/vusb/vcamera.h"
    if ! grep -q '^#undef FUZZ_PTP' "$vcamera_h"; then
        log "$vcamera_h has no '#undef FUZZ_PTP' line: the source changed, check the vusb trap by hand"
        exit 1
    fi
    sed -i 's/^#undef FUZZ_PTP/#define FUZZ_PTP 1/' "$vcamera_h"

    (
        cd "$srcdir"
        # --with-libusb*=no: the vusb driver claims `usb:001,001`; no real USB driver beside it.
        ./configure --prefix="$prefix" \
            --enable-vusb \
            --with-camlibs=ptp2,directory \
            --with-libusb-1.0=no --with-libusb=no \
            --disable-serial --disable-ptpip \
            --disable-nls --disable-docs --disable-internal-docs \
            --without-jpeg --with-libxml-2.0=no --with-libcurl=no --without-gdlib \
            --disable-dependency-tracking \
            >"$cache/configure.log" 2>&1 || {
            tail -n 40 "$cache/configure.log" >&2
            exit 1
        }
        make -j2 >"$cache/make.log" 2>&1 || {
            tail -n 40 "$cache/make.log" >&2
            exit 1
        }
        make install >"$cache/install.log" 2>&1 || {
            tail -n 40 "$cache/install.log" >&2
            exit 1
        }
    )
    for lib in vusb disk; do
        if ! ls "$prefix"/lib/libgphoto2_port/*/"$lib".so >/dev/null 2>&1; then
            log "the build has no $lib port driver under $prefix/lib/libgphoto2_port"
            exit 1
        fi
    done
    for lib in ptp2 directory; do
        if ! ls "$prefix"/lib/libgphoto2/*/"$lib".so >/dev/null 2>&1; then
            log "the build has no $lib camlib under $prefix/lib/libgphoto2"
            exit 1
        fi
    done
    rm -rf "$work"
    printf '%s\n' "$want_stamp" >"$stamp"
    log "built"
fi

camlibs="$(find "$prefix/lib/libgphoto2" -mindepth 1 -maxdepth 1 -type d | head -n 1)"
iolibs="$(find "$prefix/lib/libgphoto2_port" -mindepth 1 -maxdepth 1 -type d | head -n 1)"
vcamera="$(find "$prefix/share/libgphoto2_port" -mindepth 2 -maxdepth 2 -type d -name vcamera | head -n 1)"
if [ -z "$camlibs" ] || [ -z "$iolibs" ] || [ -z "$vcamera" ]; then
    log "the build in $prefix lacks camlib, iolib or vcamera folders; delete $cache and rerun"
    exit 1
fi

# The virtual camera's pictures (read once per process when the port opens).
if [ ! -f "$sample_jpeg" ]; then
    log "missing $sample_jpeg (the JPEG the virtual camera duplicates on capture)"
    exit 1
fi
mkdir -p "$vcamera/DCIM/100NIKON"
cp "$sample_jpeg" "$vcamera/DCIM/100NIKON/DSC_0001.JPG"

cat >"$cache/env.sh" <<EOF
# Written by .ci/gphoto2-vusb.sh: build and run against libgphoto2 $version with vusb.
export PKG_CONFIG_PATH="$prefix/lib/pkgconfig\${PKG_CONFIG_PATH:+:\$PKG_CONFIG_PATH}"
export LD_LIBRARY_PATH="$prefix/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export CAMLIBS="$camlibs"
export IOLIBS="$iolibs"
export KREISEL_GPHOTO2_VUSB_DIR="$vcamera"
EOF
log "environment for the tests: . $cache/env.sh"
cat "$cache/env.sh"
