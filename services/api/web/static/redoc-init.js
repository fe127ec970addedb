// ReDoc from the npm build: no CDN, no inline script (the page's CSP).
const el = document.getElementById("redoc");
Redoc.init(el.dataset.specUrl, { hideDownloadButton: false }, el);
