#!/usr/bin/env bash
# Rebuild the page's vendored three.js (service/web/vendor/): npm installs the versions
# package.json pins, esbuild bundles entry.js into one minified ES module, and three's
# licence is copied beside it. Only needed to change the version; the page needs no build.
set -euo pipefail
cd "$(dirname "$0")"
npm install --no-audit --no-fund --no-package-lock --silent
out=../../service/web/vendor
mkdir -p "$out"
node_modules/.bin/esbuild entry.js --bundle --minify --format=esm --legal-comments=none \
  --banner:js="/* three.js $(node -p "JSON.parse(require('fs').readFileSync('node_modules/three/package.json')).version") (MIT: three.LICENSE), the parts service/web/viewer.js uses: tools/vendor-three/build.sh */" \
  --outfile="$out/three-viewer.min.js"
cp node_modules/three/LICENSE "$out/three.LICENSE"
echo "three $(node -p "JSON.parse(require('fs').readFileSync('node_modules/three/package.json')).version") -> $out/three-viewer.min.js ($(wc -c < "$out/three-viewer.min.js") bytes)"
