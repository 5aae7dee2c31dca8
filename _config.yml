title: "MILO: Model-based Imitation Learning from Offline data"
author: The milo_lite authors
copyright: "2026"
only_build_toc_files: true
bibtex_bibfiles: ["book/references.bib"]
exclude_patterns: [".venv/*", "_build/*", "data/*", "results/*", "tests/*", "README.md", ".pytest_cache/*", "**.ipynb_checkpoints"]

execute:
  execute_notebooks: force   # the library is the source: always re-run, never trust a cache
  timeout: 900
  allow_errors: false
  stderr_output: remove-warn

parse:
  myst_enable_extensions: [amsmath, dollarmath, colon_fence, deflist]

html:
  favicon: book/_static/favicon.png
  use_repository_button: false
  home_page_in_navbar: true

latex:
  latex_documents:
    targetname: milo_book.tex

sphinx:
  extra_extensions:
    - sphinx-mathjax-offline   # MathJax served from the book itself: math renders without network
    - sphinx_proof             # numbered Algorithm boxes for the paper's algorithms
  local_extensions:
    offline_fixes: book/_ext
  config:
    html_context:
      default_mode: light
    nb_merge_streams: true
    bibtex_reference_style: author_year
    nb_render_markdown_format: myst   # display(Markdown(...)) outputs parsed as MyST: pipe tables become tables
    numfig: true
    math_numfig: true
    numfig_secnum_depth: 1
    suppress_warnings: ["mystnb.unknown_mime_type"]
    nb_ipywidgets_js: {}   # no CDN scripts: the book must work offline (widgets need a kernel anyway)
    html_show_copyright: false
