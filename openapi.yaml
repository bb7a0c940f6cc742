openapi: 3.1.0
info:
  title: terrasense
  version: 0.1.0
paths:
  /healthz:
    get:
      summary: placeholder
