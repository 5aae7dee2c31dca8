format: jb-book
root: book/index
parts:
  - caption: Foundations
    numbered: true
    chapters:
      - file: book/introduction
      - file: book/covariate_shift
      - file: book/tabular_milo
