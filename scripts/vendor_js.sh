#!/usr/bin/env bash
# The dashboard's JavaScript: uPlot, fetched from the npm registry at a pinned version, its
# tarball checked against the registry's pinned sha512 integrity, and the files `ciql ui`
# serves copied into client/ui/vendor/uplot-VERSION/ (committed, so a build needs no
# network). `scripts/vendor_js.sh --check` fetches it again and fails if a committed file
# differs from the tarball's. SHA256SUMS in the folder lists the committed files' digests;
# a client test checks them, so a hand-edited vendored file fails the tests.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
version=1.6.32
integrity="sha512-KIMVnG68zvu5XXUbC4LQEPnhwOxBuLyW1AHtpm6IKTXImkbLgkMy+jabjLgSLMasNuGGzQm/ep3tOkyTxpiQIw=="
url="https://registry.npmjs.org/uplot/-/uplot-$version.tgz"
dest="$root/client/ui/vendor/uplot-$version"
files=(dist/uPlot.iife.min.js dist/uPlot.min.css LICENSE)

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
curl -fsSL "$url" -o "$work/uplot.tgz" || { echo "vendor_js: downloading $url failed" >&2; exit 1; }
got="sha512-$(openssl dgst -sha512 -binary "$work/uplot.tgz" | base64 -w0)"
if [ "$got" != "$integrity" ]; then
  echo "vendor_js: $url has integrity $got, not the pinned $integrity" >&2
  exit 1
fi
tar -xzf "$work/uplot.tgz" -C "$work"

if [ "${1:-}" = "--check" ]; then
  for f in "${files[@]}"; do
    cmp -s "$work/package/$f" "$dest/$(basename "$f")" \
      || { echo "vendor_js: $dest/$(basename "$f") differs from uplot $version's $f" >&2; exit 1; }
  done
  echo "vendor_js: client/ui/vendor/uplot-$version is uplot $version from the npm registry"
  exit 0
fi

mkdir -p "$dest"
for f in "${files[@]}"; do
  cp "$work/package/$f" "$dest/"
done
(cd "$dest" && sha256sum "${files[@]##*/}" > SHA256SUMS)
echo "vendor_js: uplot $version (integrity checked) into ${dest#"$root"/}"
