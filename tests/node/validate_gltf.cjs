// Validate a .gltf (or .glb) with the Khronos glTF-Validator; print its report as JSON on stdout.
// Usage: node validate_gltf.cjs FILE. External resources (images, buffers) are read beside FILE.
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const file = process.argv[2];
if (!file) {
    console.error("usage: node validate_gltf.cjs FILE");
    process.exit(2);
}
const dir = path.dirname(path.resolve(file));
validator
    .validateBytes(new Uint8Array(fs.readFileSync(file)), {
        uri: path.basename(file),
        maxIssues: 0, // every issue
        externalResourceFunction: (uri) =>
            new Promise((resolve, reject) => {
                fs.readFile(path.resolve(dir, decodeURIComponent(uri)), (err, data) =>
                    err ? reject(err.toString()) : resolve(new Uint8Array(data)));
            }),
    })
    .then(
        (report) => process.stdout.write(JSON.stringify(report) + "\n"),
        (error) => {
            console.error("validator could not run: " + error);
            process.exit(3);
        });
