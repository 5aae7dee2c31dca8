"""Keep the rendered book clean offline.

sphinx-thebe 0.3.1 registers its inline configuration script once per
``env-before-read-docs`` event, which Jupyter Book fires twice, so every page
declared ``const THEBE_JS_URL`` twice: a SyntaxError in the browser console.
We drop exact duplicate scripts from each page.
"""


def _dedupe_scripts(app, pagename, templatename, context, doctree):
    seen, unique = set(), []
    for js in context.get("script_files", []):
        # the copies differ only in filename None vs "" (one went through a pickled env)
        key = (getattr(js, "filename", None) or "",
               tuple(sorted((k, str(v)) for k, v in getattr(js, "attributes", {}).items())))
        if key not in seen:
            seen.add(key)
            unique.append(js)
    if "script_files" in context:
        context["script_files"][:] = unique


def setup(app):
    app.connect("html-page-context", _dedupe_scripts, priority=100)  # early: html-page-context stops at the first handler that returns
    return {"parallel_read_safe": True, "parallel_write_safe": True}
