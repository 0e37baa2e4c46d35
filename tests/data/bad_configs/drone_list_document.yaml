# breaks: a list instead of a mapping
# expect: line 3: <document>
- vehicle: {id: 3, sysid: 3, url: 'udpin://127.0.0.1:14542'}  # <-- broken here
