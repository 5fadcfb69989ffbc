"""schemathesis hooks (schemathesis.toml ``hooks``): POST /objects takes the mesh file itself
as model/gltf-binary, model/obj or model/stl, which schemathesis has no serializer for; they
are bytes, sent as its application/octet-stream bodies are."""

import schemathesis

schemathesis.serializer.alias(["model/gltf-binary", "model/obj", "model/stl"], "application/octet-stream")
