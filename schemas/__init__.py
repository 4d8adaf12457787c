"""The JSON Schemas of the message kinds, one `<kind>.json` each: installed as the package
`peopleflow.schemas` (see pyproject.toml) and read by peopleflow.messages through importlib.resources."""
