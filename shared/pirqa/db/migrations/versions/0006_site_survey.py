"""sites.survey_upload_id: the upload a site's structure jobs read their bounds from

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-20 22:40:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('sites', schema=None) as batch_op:
        batch_op.add_column(sa.Column('survey_upload_id', sa.String(length=36), nullable=True))
        batch_op.create_foreign_key(batch_op.f('fk_sites_survey_upload_id_uploads'), 'uploads',
                                    ['survey_upload_id'], ['id'], ondelete='SET NULL')


def downgrade() -> None:
    with op.batch_alter_table('sites', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('fk_sites_survey_upload_id_uploads'),
                                 type_='foreignkey')
        batch_op.drop_column('survey_upload_id')
