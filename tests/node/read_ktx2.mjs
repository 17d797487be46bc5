// Reads KTX 2.0 files with npm's ktx-parse (an independent reader) for tests/test_export_cube_ktx2.py.
// Usage: node read_ktx2.mjs OUT_DIR FILE...
// Prints one JSON object: per file its header fields, level index (offset in the file, byte lengths),
// the first DFD block and the key/value data (values as text, trailing NUL dropped); and writes
// each level's bytes to OUT_DIR/<file name>.level<k>.bin for Python to decode as float16.
import { readFileSync, writeFileSync } from 'node:fs';
import { basename, join } from 'node:path';
import { read } from 'ktx-parse';

const [outDir, ...files] = process.argv.slice(2);
const report = {};
for (const file of files) {
  const bytes = new Uint8Array(readFileSync(file));
  const c = read(bytes);
  const keyValue = {};
  for (const [key, value] of Object.entries(c.keyValue)) {
    const text = typeof value === 'string' ? value : new TextDecoder().decode(value);
    keyValue[key] = text.endsWith('\0') ? text.slice(0, -1) : text;
  }
  const levels = c.levels.map((level, k) => {
    writeFileSync(join(outDir, `${basename(file)}.level${k}.bin`), level.levelData);
    return {
      byteOffset: level.levelData.byteOffset - bytes.byteOffset,
      byteLength: level.levelData.byteLength,
      uncompressedByteLength: level.uncompressedByteLength,
    };
  });
  report[basename(file)] = {
    fileLength: bytes.byteLength,
    vkFormat: c.vkFormat, typeSize: c.typeSize,
    pixelWidth: c.pixelWidth, pixelHeight: c.pixelHeight, pixelDepth: c.pixelDepth,
    layerCount: c.layerCount, faceCount: c.faceCount, supercompressionScheme: c.supercompressionScheme,
    levels, dfd: c.dataFormatDescriptor[0], keyValue,
  };
}
process.stdout.write(JSON.stringify(report));
