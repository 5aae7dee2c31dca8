format: jb-book
root: book/index
parts:
  - caption: Foundations
    numbered: true
    chapters:
      - file: book/introduction
      - file: book/notation
      - file: book/covariate_shift
      - file: book/tabular_milo
      - file: book/random_mdps
  - caption: Calibrated models beyond tables
    numbered: true
    chapters:
      - file: book/knr
      - file: book/gp
  - caption: The practical algorithm
    numbered: true
    chapters:
      - file: book/practical_milo
  - caption: MILO on MuJoCo
    numbered: true
    chapters:
      - file: book/data
      - file: book/neural_milo
      - file: book/reproducing
  - caption: Offline RL
    numbered: true
    chapters:
      - file: book/offline_rl
  - caption: Appendices
    chapters:
      - file: book/reproduction_log
      - file: book/appendix_performance
      - file: book/bibliography
